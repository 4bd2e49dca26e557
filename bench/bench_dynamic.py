"""Dynamic worlds, offline: three driving policies on the same seeded worlds, in one run.

    python bench/bench_dynamic.py [--worlds 120] [--jobs 2] [--out bench/results/dynamic.md] [--rows runs.json]

Worlds: :mod:`bench.dynamic_worlds` (unknown static obstacles, 1..10 movers slower than the
robot, narrow passages: doors and corridors). Runs: :func:`sim_robot.offline.run_offline` on the
simulator's physics (200 Hz) and sensors (IR and ultrasonic at 10 Hz), the control at 50 Hz, on
a simulated clock (faster than real time), seed = the world's seed. Policies:

* ``blind``: the mission pipeline driving the plan made on the known map (today's behaviour);
* ``braitenberg``: the reactive IR-ring avoider heading for the goal;
* ``full``: the pipeline fed with the sensors (perception, replanning, safety) -- whatever of it
  exists in this tree: the table says whether it had perception.

Per policy: success rate (``succeeded``: goal reached, no contact at all); robot-at-fault
contacts (``robot_speed_toward_mm_s`` above 1 mm/s, ``sim_robot.offline.FAULT_MM_S``, the
mission pipeline's rule; the target being 0 for ``full``), the contacts at 0..1 mm/s toward (a
robot turning on the spot while something walks into it; reported apart) and all contacts;
time to goal divided by the time of the ``blind`` pipeline on the same world with every obstacle
known and static (planned on the full map, movers removed), median and 90th percentile over the
succeeded runs; replans; the replan latency p50 / p99 over all replans (sensor sample to the
first command on the new path; the target p99 is below one control period, 20 ms); the time
spent waiting. Exit status 0 (the figures are the result; no target is asserted here).
"""

from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import os
import platform
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench.dynamic_worlds import make_case  # noqa: E402

POLICIES = ("blind", "braitenberg", "full")


def _job(args: tuple[int, str]) -> dict:
    from sim_robot.offline import FAULT_MM_S, OfflineConfig, run_offline, static_world

    seed, policy = args
    case = make_case(seed)
    cfg = OfflineConfig(seed=seed, max_time_s=time_limit_s(case))
    if policy == "reference":
        res = run_offline(static_world(case.world), case.start, case.goal, "blind", case.world.map, cfg, record=False)
    else:
        res = run_offline(case.world, case.start, case.goal, policy, case.known, cfg, record=False)
    return {"seed": seed, "layout": case.layout, "policy": policy, "movers": len(case.world.movers),
            "state": res.outcome.state, "code": res.outcome.code, "time_s": res.time_s,
            "contacts": res.contacts, "contacts_total": res.contacts_total, "replans": res.replans,
            "creep_contacts": sum(1 for e in res.contact_events if 0.0 < e["robot_speed_toward_mm_s"] <= FAULT_MM_S),
            "blocked_s": res.blocked_s, "limit_s": cfg.max_time_s, "latencies_s": res.replan_latencies_s, "perception": res.perception,
            "wall_s": res.wall_time_s, "sim_s": res.sim_time_s}


def time_limit_s(case) -> float:
    """The time every policy gets on a world (s): 3 times the duration of the known-static plan's
    reference (planned on the full map, movers removed) plus 60 s -- the same for all policies
    (the harness's own default gives a driver without a reference 60 s and the pipeline 2 T + 30 s).
    Waiting for movers at a door or in a corridor takes time; a run that gets there later is
    slower (the time ratio says by how much), not a failure."""
    from nav.mission import mission_reference
    from nav.tracking.reference import plan_backing_out
    from sim_robot.offline import OfflineConfig

    cfg = OfflineConfig()
    move, res, _ = plan_backing_out(case.world.map, case.start[:2], case.goal, cfg.planner, margin_mm=cfg.margin_mm)
    if not res.ok:
        return 120.0
    ref = mission_reference(res.segments, case.start, cfg.speed_mm_s, cfg.accel_mm_s2, cfg.tolerance_mm,
                            back_out=move)
    return 3.0 * ref.duration_s + 60.0


def _pct(values: list[float], q: float) -> float | None:
    if not values:
        return None
    v = sorted(values)
    return v[min(len(v) - 1, max(0, math.ceil(q * len(v)) - 1))]


def _fmt(v, nd=2, unit="") -> str:
    return "-" if v is None else f"{v:.{nd}f}{unit}"


def summarise(rows: list[dict], n_worlds: int) -> tuple[str, dict]:
    ref = {r["seed"]: r for r in rows if r["policy"] == "reference"}
    out, figures = [], {}
    out.append("| policy | perception | succeeded | robot-at-fault contacts (worlds) | at 0..1 mm/s | all contacts | "
               "time / known-static time, median (p90) | replans (mean per run) | replan latency p50 / p99 | "
               "waiting, mean | failures |")
    out.append("|---|---|---|---|---|---|---|---|---|---|---|")
    for pol in POLICIES:
        rs = [r for r in rows if r["policy"] == pol]
        if not rs:
            continue
        ok = [r for r in rs if r["state"] == "succeeded"]
        ratios = [r["time_s"] / ref[r["seed"]]["time_s"] for r in ok
                  if r["seed"] in ref and ref[r["seed"]]["state"] == "succeeded" and ref[r["seed"]]["time_s"] > 0]
        lat = [v for r in rs for v in r["latencies_s"]]
        fault = sum(r["contacts"] for r in rs)
        fault_worlds = sum(1 for r in rs if r["contacts"] > 0)
        codes: dict[str, int] = {}
        for r in rs:
            if r["state"] != "succeeded":
                codes[r["code"] or r["state"]] = codes.get(r["code"] or r["state"], 0) + 1
        replans = sum(r["replans"] for r in rs)
        # the harness's former limit, for comparison: twice the known-static reference's duration T plus 30 s
        within = sum(1 for r in ok if r.get("limit_s") is None or r["time_s"] <= 2.0 * (r["limit_s"] - 60.0) / 3.0 + 30.0)
        perception = "yes" if all(r["perception"] for r in rs) else ("partly" if any(r["perception"] for r in rs)
                                                                       else "no")
        p50, p99 = _pct(lat, 0.5), _pct(lat, 0.99)
        med = statistics.median(ratios) if ratios else None
        figures[pol] = {"succeeded": len(ok), "runs": len(rs), "fault_contacts": fault, "ratio_median": med,
                        "replans": replans, "latency_p99_ms": None if p99 is None else p99 * 1e3}
        out.append(
            f"| {pol} | {perception} | {len(ok)}/{len(rs)} ({100.0 * len(ok) / len(rs):.0f} %; {within} within 2 T + 30 s) | "
            f"{fault} ({fault_worlds}) | "
            f"{sum(r.get('creep_contacts', 0) for r in rs)} | "
            f"{sum(r['contacts_total'] for r in rs)} | {_fmt(med)} ({_fmt(_pct(ratios, 0.9))}) | "
            f"{replans} ({replans / len(rs):.2f}) | "
            f"{_fmt(None if p50 is None else p50 * 1e3, 2, ' ms')} / {_fmt(None if p99 is None else p99 * 1e3, 2, ' ms')} | "
            f"{_fmt(statistics.mean(r['blocked_s'] for r in rs), 1, ' s')} | "
            f"{', '.join(f'{k} {v}' for k, v in sorted(codes.items())) or '-'} |")
    refs = list(ref.values())
    out.append("")
    out.append(f"Reference (every obstacle known and static, movers removed, blind pipeline): "
               f"{sum(r['state'] == 'succeeded' for r in refs)}/{len(refs)} succeeded, median time "
               f"{_fmt(statistics.median(r['time_s'] for r in refs) if refs else None, 1, ' s')}. "
               f"Worlds: {n_worlds} ("
               + ", ".join(f"{lay} {sum(1 for r in refs if r['layout'] == lay)}" for lay in ("open", "door", "corridor"))
               + f"), movers per world {min(r['movers'] for r in refs)}..{max(r['movers'] for r in refs)}. "
               f"Simulated {sum(r['sim_s'] for r in rows):.0f} s in {sum(r['wall_s'] for r in rows):.0f} s of "
               f"CPU (runs only).")
    return "\n".join(out), figures


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--worlds", type=int, default=120, help="number of seeded worlds (default 120)")
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1), help="worker processes (default 2)")
    ap.add_argument("--policies", default=",".join(POLICIES), help="comma-separated subset of " + ",".join(POLICIES))
    ap.add_argument("--out", default=None, help="also write the table (Markdown) to this file")
    ap.add_argument("--rows", default=None, metavar="FILE.json", help="also write every run's figures (JSON)")
    ns = ap.parse_args(argv)
    policies = [p for p in ns.policies.split(",") if p]
    for p in policies:
        if p not in POLICIES:
            ap.error(f"unknown policy {p!r}")
    seeds = range(ns.first_seed, ns.first_seed + ns.worlds)
    jobs = [(s, p) for s in seeds for p in ("reference", *policies)]
    t0 = time.perf_counter()
    rows: list[dict] = []
    ctx = mp.get_context("fork") if hasattr(os, "fork") else mp.get_context()
    if ns.jobs > 1:
        with ctx.Pool(ns.jobs) as pool:
            for i, row in enumerate(pool.imap_unordered(_job, jobs, chunksize=2), 1):
                rows.append(row)
                if i % 20 == 0 or i == len(jobs):
                    print(f"  {i}/{len(jobs)} runs, {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    else:
        for i, job in enumerate(jobs, 1):
            rows.append(_job(job))
            if i % 20 == 0 or i == len(jobs):
                print(f"  {i}/{len(jobs)} runs, {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    table, _ = summarise(rows, ns.worlds)
    head = (f"bench_dynamic: {ns.worlds} worlds (seeds {seeds.start}..{seeds.stop - 1}), policies {', '.join(policies)}, "
            f"{ns.jobs} processes, {time.perf_counter() - t0:.0f} s wall; {platform.machine()}, "
            f"{os.cpu_count()} cores, Python {platform.python_version()}")
    print(head)
    print(table)
    if ns.out:
        Path(ns.out).write_text(head + "\n\n" + table + "\n", encoding="utf-8")
    if ns.rows:
        import json

        rows.sort(key=lambda r: (r["seed"], r["policy"]))
        Path(ns.rows).write_text(json.dumps(rows, indent=0) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
