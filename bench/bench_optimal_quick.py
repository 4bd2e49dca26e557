"""Quick timing of the exact planner on seeded random maps (bench/maps.py).

Prints, per map size, the median over seeds of: the first query on a fresh map (includes the
per-map preprocessing, i.e. store + query) and a repeated query on the same map (warm cache),
in ms, plus the median path length and how many plans were ok. Run:
``.venv/bin/python bench/bench_optimal_quick.py [--seeds 5]``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.maps import random_map
from nav.planners.optimal import OptimalPlanner
from nav.planning import plan


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--sizes", default="10,20,40,80,160")
    args = ap.parse_args()
    print(f"{'n':>5} {'first_ms':>9} {'warm_ms':>8} {'plan_ms':>8} {'length':>9} {'ok':>5}")
    for n in [int(x) for x in args.sizes.split(",")]:
        first, warm, full, lengths, oks = [], [], [], [], 0
        for seed in range(args.seeds):
            world, start, goal = random_map(n, seed)
            t0 = time.perf_counter()
            OptimalPlanner(world).compute(start, goal)
            first.append((time.perf_counter() - t0) * 1e3)
            t0 = time.perf_counter()
            OptimalPlanner(world).compute(start, goal)
            warm.append((time.perf_counter() - t0) * 1e3)
            res = plan(world, start, goal, "optimal")  # with validation and sampling
            full.append(res.plan_time_ms)
            oks += res.ok
            if res.length_mm is not None:
                lengths.append(res.length_mm)
        med = statistics.median
        print(f"{n:>5} {med(first):>9.2f} {med(warm):>8.2f} {med(full):>8.2f} {med(lengths):>9.1f} {oks:>3}/{args.seeds}")


if __name__ == "__main__":
    main()
