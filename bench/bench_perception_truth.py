"""Perception against the truth, offline: how often static things get a velocity, how well movers do.

    python bench/bench_perception_truth.py [--worlds 30] [--first-seed 0] [--jobs 1]

On the worlds of :mod:`bench.dynamic_worlds`, the ``full`` pipeline runs offline
(:func:`sim_robot.offline.run_offline`, the bench's time limit); at every ultrasonic reading (10 Hz)
each sensed obstacle (:meth:`nav.perception.Perception.obstacles`, moved from the odometry frame
to the truth's with the robot's odometry and true poses) is matched with the nearest true thing
(a static obstacle's surface or a mover's disk, by the distance from the sensed centre) within the
sensed radius plus 100 mm; the others are not counted. Figures (samples are obstacle x reading):

* static: the samples matched with a static obstacle, the share of them with a velocity (the
  *false-mover rate*) and their mean reported speed (mm/s);
* movers: the samples matched with a mover walking (true speed > 1 mm/s), the share with a
  velocity, the mean velocity error |v_est - v_true| (mm/s; a missing velocity counts as 0), and
  the median age (s since the track's first return) of a mover track at its first velocity;
* the runs' outcomes (succeeded, at-fault contacts, replans), as bench/bench_dynamic.py counts them.

A diagnostic for perception work (docs/perception.md), not a target of the issue.
Units: mm, mm/s, s.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def _job(seed: int) -> dict:
    import sim_robot.offline as off
    from bench.bench_dynamic import time_limit_s
    from bench.dynamic_worlds import make_case

    case = make_case(seed)
    holder: dict = {}

    class _Sim(off.Simulator):  # the run's simulator, kept to read its truth
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            holder["sim"] = self

    stats = {"static_n": 0, "static_v": 0, "static_speed": 0.0, "mover_n": 0, "mover_v": 0, "mover_err": 0.0,
             "first_v_age": []}
    statics = [ob for ob in case.world.map.obstacles]
    smap = case.world.map
    mover_tracks: dict[str, bool] = {}

    class _Driver(off.PipelineDriver):
        def ultrasonic(self, stamp, ranges_mm):
            super().ultrasonic(stamp, ranges_mm)
            sim = holder.get("sim")
            if sim is None or self.run is None or self.run.perception is None:
                return
            o = sim.odometry()
            tx, ty, tth = sim.truth()
            ox, oy, oth = o["x"], o["y"], o["theta"]
            dth = tth - oth
            c, s = math.cos(dth), math.sin(dth)
            movers = sim.world_state()["movers"]
            for ob in self.run.perception.obstacles(stamp):
                # the odometry frame to the truth's: rigid motion taking the odometry pose to the true one
                rx, ry = ob.center[0] - ox, ob.center[1] - oy
                x, y = tx + c * rx - s * ry, ty + s * rx + c * ry
                best, kind, mv = math.inf, None, None
                if statics:
                    d, _ = smap.point_clearance((x, y), 0.0)
                    best, kind = d, "static"
                for m in movers:
                    d = math.hypot(x - m["center"][0], y - m["center"][1]) - m["radius"]
                    if d < best:
                        best, kind, mv = d, "mover", m
                if kind is None or best > ob.radius + 100.0:
                    continue
                v = ob.velocity
                if kind == "static":
                    stats["static_n"] += 1
                    if v is not None:
                        stats["static_v"] += 1
                        stats["static_speed"] += math.hypot(*v)
                else:
                    tv = mv["velocity"]
                    if math.hypot(*tv) <= 1.0:
                        continue
                    stats["mover_n"] += 1
                    # the estimate in the truth frame
                    ev = (0.0, 0.0) if v is None else (c * v[0] - s * v[1], s * v[0] + c * v[1])
                    stats["mover_err"] += math.hypot(ev[0] - tv[0], ev[1] - tv[1])
                    if v is not None:
                        stats["mover_v"] += 1
                        if not mover_tracks.get(ob.id):
                            mover_tracks[ob.id] = True
                            stats["first_v_age"].append(stamp - ob.first_seen)
                    else:
                        mover_tracks.setdefault(ob.id, False)

    off.Simulator = _Sim
    try:
        cfg = off.OfflineConfig(seed=seed, max_time_s=time_limit_s(case))
        res = off.run_offline(case.world, case.start, case.goal, _Driver(), case.known, cfg, record=False)
    finally:
        off.Simulator = _Sim.__mro__[1]
    stats.update(seed=seed, layout=case.layout, state=res.outcome.state, code=res.outcome.code,
                 contacts=res.contacts, replans=res.replans, time_s=res.time_s)
    return stats


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--worlds", type=int, default=30)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--per-world", action="store_true", help="print one line per world too")
    ns = ap.parse_args(argv)
    seeds = list(range(ns.first_seed, ns.first_seed + ns.worlds))
    if ns.jobs > 1:
        with mp.get_context("fork").Pool(ns.jobs) as pool:
            rows = pool.map(_job, seeds, chunksize=1)
    else:
        rows = [_job(s) for s in seeds]
    if ns.per_world:
        for r in rows:
            print(f"seed {r['seed']:3d} {r['layout']:8s} {r['state']:9s} {r['code'] or '':18s} "
                  f"fault {r['contacts']} replans {r['replans']:3d} t {r['time_s']:6.1f} s  "
                  f"static {r['static_v']}/{r['static_n']}  mover {r['mover_v']}/{r['mover_n']}")
    sn, sv = sum(r["static_n"] for r in rows), sum(r["static_v"] for r in rows)
    mn, mv = sum(r["mover_n"] for r in rows), sum(r["mover_v"] for r in rows)
    ages = [a for r in rows for a in r["first_v_age"]]
    print(f"worlds {len(rows)} (seeds {seeds[0]}..{seeds[-1]}): succeeded "
          f"{sum(r['state'] == 'succeeded' for r in rows)}, at-fault contacts {sum(r['contacts'] for r in rows)}, "
          f"replans {sum(r['replans'] for r in rows)} ({sum(r['replans'] for r in rows) / len(rows):.1f} a run)")
    by = {}
    for r in rows:
        by.setdefault(r["layout"], []).append(r["state"] == "succeeded")
    print("  by kind: " + ", ".join(f"{k} {sum(v)}/{len(v)}" for k, v in sorted(by.items())))
    print(f"  static samples {sn}: false-mover rate {100.0 * sv / max(sn, 1):.1f} %, "
          f"mean false speed {sum(r['static_speed'] for r in rows) / max(sv, 1):.0f} mm/s")
    print(f"  walking-mover samples {mn}: with a velocity {100.0 * mv / max(mn, 1):.1f} %, "
          f"mean velocity error {sum(r['mover_err'] for r in rows) / max(mn, 1):.0f} mm/s; "
          f"mover tracks with a velocity {len(ages)}, age at the first "
          f"{'-' if not ages else f'{statistics.median(ages):.2f}'} s (median)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
