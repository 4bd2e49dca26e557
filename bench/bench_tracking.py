"""SMC vs Kanayama on the paper's scenarios, offline, in a few seconds.

Usage: .venv/bin/python bench/bench_tracking.py [--speed 200]
For every paper goal, plans with ``auto`` from the paper's initial pose (200, 0, pi/4) and
tracks the same path with both controllers, without noise and with seeded wheel noise (seed 1),
on the kinematic model of equation (1) at 50 Hz. Prints a markdown table of the final error,
RMS and max lateral error y_e, and the driven clearance (mm).
"""

from __future__ import annotations

import argparse

from nav.planning import plan
from nav.scenarios import scenarios, start_pose
from nav.tracking.simulate import simulate


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--speed", type=float, default=200.0, help="cruise speed, mm/s")
    a = ap.parse_args()
    pose = start_pose()
    print(f"command: python bench/bench_tracking.py --speed {a.speed:g}\n")
    print("| scenario | goal | seed | controller | reached | final error | rms y_e | max y_e | driven clearance |")
    print("|---|---|---|---|---|---:|---:|---:|---:|")
    for s in scenarios().values():
        for g in s.goals:
            res = plan(s.map, pose[:2], g, "auto")
            for seed in (None, 1):
                for ctrl in ("smc", "kanayama"):
                    r = simulate(res, s.map, pose, controller=ctrl, speed_mm_s=a.speed, noise_seed=seed)
                    print(f"| {s.name} | ({g[0]:g}, {g[1]:g}) | {seed if seed is not None else '-'} | {ctrl} | "
                          f"{'yes' if r.reached else 'no'} | {r.final_error_mm:.2f} | {r.rms_lateral_error_mm:.2f} | "
                          f"{r.max_lateral_error_mm:.2f} | {r.min_clearance_mm:.1f} |")


if __name__ == "__main__":
    main()
