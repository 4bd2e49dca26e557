"""Time the paper's strategies (and the others) on the paper maps, warm, in a few seconds.

Usage: .venv/bin/python bench/bench_paper_strategies.py [--repeat 50]
Prints a markdown table: per planner, the median over the 7 paper requests of the best-of-3
mean time of ``plan()`` (checks, planner, 5 mm sampling, validation) and of the planner's
``compute()`` alone. The peer in the same run is the exact planner.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import timeit

from nav.planning import make_planner, plan
from nav.scenarios import scenarios, start_pose


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=50)
    a = ap.parse_args()
    start = start_pose()[:2]
    reqs = [(s.map, g) for s in scenarios().values() for g in s.goals]
    print(f"machine: {os.cpu_count()} CPUs, Python {platform.python_version()}; "
          f"command: python bench/bench_paper_strategies.py --repeat {a.repeat}\n")
    print("| planner | plan() median (ms) | plan() max (ms) | compute() median (ms) | ok |")
    print("|---|---:|---:|---:|---:|")
    for name in ("turning_point", "free_segments", "auto", "optimal"):
        tp, tc, ok = [], [], 0
        for world, goal in reqs:
            ok += plan(world, start, goal, name).ok
            tp.append(min(timeit.repeat(lambda: plan(world, start, goal, name), number=a.repeat, repeat=3)) / a.repeat)
            if name != "auto":
                tc.append(min(timeit.repeat(lambda: make_planner(name, world).compute(start, goal),
                                            number=a.repeat, repeat=3)) / a.repeat)
        med_c = f"{statistics.median(tc) * 1e3:.3f}" if tc else "-"
        print(f"| {name} | {statistics.median(tp) * 1e3:.3f} | {max(tp) * 1e3:.3f} | {med_c} | {ok}/{len(reqs)} |")


if __name__ == "__main__":
    main()
