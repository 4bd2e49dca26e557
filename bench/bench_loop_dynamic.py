"""The control loop's budget in the real service with a busy dynamic world (issue 12: "no overruns
at 50 Hz on the 2-core machine with 10 movers and 50 sensed clusters").

    .venv/bin/python bench/bench_loop_dynamic.py [--hz 50] [--speed 400] [--clusters 40] [--max-s 90]

Two runs in one invocation, each a real ``sim_robot`` process and a real service process on
free loopback ports (real Zenoh, real HTTP), one mission each along a 9.4 m hall
(:mod:`bench.busy_world`):

* **dynamic**: the hall with 107 small posts the robot does not know (rows 450 and 800 mm beside
  the route) and 10 movers (7 walking beside the route, 3 crossing it, yielding); the service's
  perception is topped up with ``--clusters`` synthetic static clusters 1.0..1.7 m beside the
  route, kept alive for the whole mission (what the sensors of the simulated robot produce on
  their own is ~10 clusters: 5 ultrasonic sensors at 10 Hz, nearest echo each, merge the posts'
  returns into a few large clusters), so that the perception holds about 50 clusters, 10 of
  them moving;
* **static** (the peer): the same hall and route, nothing unknown, no mover, no synthetic
  cluster: the same pipeline with nothing to sense.

The synthetic clusters are added by running the service through this file (``--service-child``:
``service.__main__.main`` with ``nav.mission.dynamic_parts`` wrapped so that each mission's
perception starts with them and keeps them); nothing else differs from ``python -m service``.
Reported from the service's own ``GET /control/stats?window_s=<mission time>``: the tick period
(p50, p99, max), the work inside a tick (p50, p99, max), overruns (period > 1.5 x nominal) and
missed deadlines; from ``khepera/perception/obstacles``: the sensed clusters (median, max,
moving); from the mission: its outcome, replans and the replan latency (sensor sample to the first
command on the new path). Prints markdown, with the machine's load average. Loopback only.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench.busy_world import GOAL, LENGTH_MM, ROUTE_Y_MM, START, busy_world  # noqa: E402

# -- the service child: python -m service with synthetic clusters ----------------------------------------


def _synthetic_tracks(per, n: int, seed: int = 7) -> list:
    import random

    from nav.perception import _Track

    rng = random.Random(seed)
    out = []
    for k in range(n):
        x = rng.uniform(600.0, LENGTH_MM - 600.0)
        y = ROUTE_Y_MM + rng.choice((-1.0, 1.0)) * rng.uniform(1000.0, 1700.0)
        tr = _Track(id=f"syn{k}", first_seen=0.0, last_seen=0.0, t=0.0, hits=10)
        for j in range(8):
            tr.points.append((0.0, x + rng.uniform(-50, 50), y + rng.uniform(-50, 50)))
        tr.cx, tr.cy = x, y
        per._tracks[tr.id] = tr
        per._fit(tr, 0.0)
        out.append(tr)
    return out


def service_child(n_clusters: int, argv: list[str]) -> int:
    import nav.mission
    import service.mission_worker as mw
    from service.__main__ import main

    original = mw.dynamic_parts

    def parts(*a, **kw):
        p = original(*a, **kw)
        per = p.perception
        if per is not None and n_clusters > 0:
            tracks = _synthetic_tracks(per, n_clusters)
            update = per.update

            def keep(now: float) -> None:  # the synthetic clusters stay seen and never missed
                for tr in tracks:
                    tr.last_seen = now
                    tr.misses = 0
                    if tr.id not in per._tracks:
                        per._tracks[tr.id] = tr
                update(now)

            per.update = keep
        return p

    mw.dynamic_parts = parts
    nav.mission.dynamic_parts = parts
    return main(argv)


# -- the benchmark ---------------------------------------------------------------------------------------


def _pct(v: list[float], q: float) -> float:
    if not v:
        return float("nan")
    s = sorted(v)
    k = (len(s) - 1) * q / 100.0
    lo, hi = math.floor(k), math.ceil(k)
    return s[lo] + (s[hi] - s[lo]) * (k - lo)


def one_run(name: str, world: dict, known: dict, clusters: int, hz: float, speed: float, max_s: float,
            tmp: str, replan_in: str = "process") -> dict:
    import httpx
    import zenoh

    from hal.zenoh_config import make_config
    from service.launch import SERVICE_READY, SIM_READY, ManagedProcess, free_port, service_cmd, sim_robot_cmd

    wfile = Path(tmp) / f"{name}.json"
    wfile.write_text(json.dumps(world))
    sim_port, zport, http = free_port(), free_port(), free_port()
    while zport == sim_port:
        zport = free_port()
    sim_cmd = sim_robot_cmd(sim_port, ["--world", str(wfile), "--pose", ",".join(map(str, START)), "--noise-seed", "1"])
    svc = service_cmd(http, zport, str(Path(tmp) / f"{name}.db"), [f"tcp/127.0.0.1:{sim_port}"],
                      ["--control-hz", f"{hz:g}", "--max-speed", f"{max(speed, 800.0):g}", "--replan-in", replan_in])
    # the same service, started through this file (synthetic clusters when asked; 0: none)
    svc = [svc[0], str(Path(__file__).resolve()), "--service-child", str(clusters), "--", *svc[3:]]
    counts: list[tuple[int, int]] = []
    lock = threading.Lock()
    with ManagedProcess(sim_cmd, SIM_READY, name="sim_robot", term_timeout=5.0) as sim:
        sim.wait_ready(30.0)
        with ManagedProcess(svc, SERVICE_READY, name="service", term_timeout=8.0) as sp:
            url = sp.wait_ready(60.0).group(1)
            conf = make_config(connect=[f"tcp/127.0.0.1:{zport}"], listen=[], multicast=False)
            session = zenoh.open(conf)

            def on_perception(sample) -> None:
                try:
                    d = json.loads(bytes(sample.payload.to_bytes()))
                except Exception:  # noqa: BLE001
                    return
                if d.get("mission_id") is None:
                    return
                sensed = [o for o in d.get("obstacles", []) if o.get("source") == "sensed"]
                with lock:
                    counts.append((len(sensed), sum(1 for o in sensed if o.get("velocity") is not None)))

            sub = session.declare_subscriber("khepera/perception/obstacles", on_perception)
            try:
                with httpx.Client(base_url=url, timeout=10.0) as c:
                    deadline = time.monotonic() + 30.0
                    while not c.get("/health").json().get("robot_connected"):
                        assert time.monotonic() < deadline, "robot not connected"
                        time.sleep(0.1)
                    r = c.post("/missions", json={"map": known, "goal": {"x": GOAL[0], "y": GOAL[1]},
                                                  "speed_mm_s": speed, "margin_mm": 20, "block_timeout_s": 60})
                    assert r.status_code == 201, r.text
                    mid = r.json()["id"]
                    while c.get(f"/missions/{mid}").json()["state"] in ("queued", "planning"):
                        time.sleep(0.01)
                    t0 = time.monotonic()
                    load0 = os.getloadavg()
                    while True:
                        doc = c.get(f"/missions/{mid}").json()
                        if doc["state"] in ("succeeded", "failed", "canceled"):
                            break
                        if time.monotonic() - t0 > max_s:
                            c.post(f"/missions/{mid}/cancel")
                        time.sleep(0.2)
                    window = time.monotonic() - t0
                    stats = c.get("/control/stats", params={"window_s": window}).json()
                    load1 = os.getloadavg()
            finally:
                sub.undeclare()
                session.close()
    with lock:
        n = [a for a, _ in counts]
        moving = [b for _, b in counts]
    return {"name": name, "replan_in": replan_in, "mission": doc, "stats": stats, "window_s": window, "clusters": n, "moving": moving,
            "load": (load0, load1)}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--service-child"]:
        n = int(argv[1])
        rest = argv[3:] if argv[2:3] == ["--"] else argv[2:]
        return service_child(n, rest)
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--hz", type=float, default=50.0, help="control rate (default 50)")
    ap.add_argument("--speed", type=float, default=400.0, help="cruise speed, mm/s (default 400)")
    ap.add_argument("--clusters", type=int, default=40, help="synthetic static clusters added (default 40)")
    ap.add_argument("--max-s", type=float, default=90.0, help="cancel a mission after this long (default 90 s)")
    ap.add_argument("--only", choices=("dynamic", "static"), default=None, help="run one of the two only")
    ap.add_argument("--replan-in", default="process,tick",
                    help="the service's --replan-in for the dynamic run, comma-separated for several runs "
                         "(default process,tick: off the tick in a worker process, and in the tick as before)")
    args = ap.parse_args(argv)
    busy = busy_world()
    hall = {k: busy[k] for k in ("name", "bounds")}
    runs = []
    with tempfile.TemporaryDirectory(prefix="bench-loop-dyn-") as tmp:
        if args.only in (None, "dynamic"):
            for mode in args.replan_in.split(","):
                runs.append(one_run(f"dynamic-{mode}", busy, {**hall, "obstacles": []}, args.clusters, args.hz,
                                    args.speed, args.max_s, tmp, mode))
        if args.only in (None, "static"):
            static = {**hall, "name": "busy-hall-static", "obstacles": [], "movers": []}
            runs.append(one_run("static", static, {**hall, "obstacles": []}, 0, args.hz, args.speed, args.max_s,
                                tmp, args.replan_in.split(",")[0]))
    print(f"## Control loop in the service, busy dynamic world vs static peer ({args.hz:g} Hz, "
          f"{args.speed:g} mm/s; {platform.processor() or platform.machine()}, {os.cpu_count()} cores)\n")
    print("| run | replan in | mission | time (s) | replans (discarded, over budget) | replan latency p50 / p99 (ms) | sensed clusters median / max "
          "(moving, median) | ticks | period p50 / p99 / max (ms) | work p50 / p99 / max (ms) | overruns | "
          "missed deadlines | load avg (1 min) start / end |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in runs:
        d, st = r["mission"], r["stats"]
        res = d.get("result") or {}
        lat = res.get("replan_latency_ms") or {}
        code = (d.get("error") or {}).get("code")
        cl = r["clusters"]
        pm, wm = st["period_ms"] or {}, st["work_ms"] or {}
        print(f"| {r['name']} | {r['replan_in']} | {d['state']}{'/' + code if code else ''} | {res.get('time_s', float('nan')):.1f} | "
              f"{res.get('replans', 0)} ({lat.get('discarded', 0)}, {lat.get('over_budget', 0)}) | "
              f"{lat.get('p50', '-')} / {lat.get('p99', '-')} | "
              f"{statistics.median(cl) if cl else 0:g} / {max(cl) if cl else 0} "
              f"({statistics.median(r['moving']) if cl else 0:g}) | {st['ticks']} | "
              f"{pm.get('p50', float('nan')):.2f} / {pm.get('p99', float('nan')):.2f} / {pm.get('max', float('nan')):.2f} | "
              f"{wm.get('p50', float('nan')):.3f} / {wm.get('p99', float('nan')):.3f} / {wm.get('max', float('nan')):.3f} | "
              f"{st['overruns']} | {st['missed_deadlines_total']} | {r['load'][0][0]:.2f} / {r['load'][1][0]:.2f} |")
    print(f"\ncontrol thread scheduling: {runs[0]['stats'].get('scheduling')}; GC in the control loop: "
          f"{runs[0]['stats'].get('gc')}")
    peer = next((r for r in runs if r["name"] == "static"), None)
    for r in runs:
        if r is peer or peer is None:
            continue
        a, b = r["stats"], peer["stats"]
        if a["work_ms"] and b["work_ms"]:
            print(f"\nratio {r['name']} / static: work p99 {a['work_ms']['p99'] / max(b['work_ms']['p99'], 1e-9):.1f}x, "
                  f"work max {a['work_ms']['max'] / max(b['work_ms']['max'], 1e-9):.1f}x, period p99 "
                  f"{a['period_ms']['p99'] / max(b['period_ms']['p99'], 1e-9):.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
