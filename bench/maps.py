"""Seeded random maps for the planner benchmarks (mm).

:func:`random_map` spreads ``n`` obstacles, about half disks and half polygons (convex and
non-convex), in a square whose side grows like ``sqrt(n)`` so that the density stays moderate
(about 15 % of the area covered), with bounds around it. Obstacles do not overlap (so that
polygon-only planners used as references accept them) but some gaps are narrower than the
robot. Start and goal sit at opposite corners, free of collision with the margin. The same
``(n, seed)`` always gives the same map.
"""

from __future__ import annotations

import math
import random

from nav.world import Bounds, CircleObstacle, Map, PolygonObstacle

Point = tuple[float, float]

#: mm of square side per sqrt(obstacle)
SIDE_PER_SQRT_N = 700.0
#: clearance kept free around start and goal (robot radius + default margin + spare)
START_GOAL_CLEAR = 70.4 + 10.0 + 30.0


def _polygon(rng: random.Random, cx: float, cy: float, size: float) -> list[Point]:
    """A random simple polygon around (cx, cy) within radius ``size``: star-shaped (possibly
    non-convex), a rectangle-like wall or a convex blob."""
    kind = rng.random()
    if kind < 0.25:  # thin wall, any direction
        a = rng.uniform(0, math.pi)
        hl, hw = size, rng.uniform(0.08, 0.2) * size
        c, s = math.cos(a), math.sin(a)
        pts = [(-hl, -hw), (hl, -hw), (hl, hw), (-hl, hw)]
        return [(cx + c * x - s * y, cy + s * x + c * y) for x, y in pts]
    k = rng.randint(4, 8)
    base = sorted(rng.uniform(0, 2 * math.pi) for _ in range(k))
    # spread the angles a bit so that the polygon is not degenerate
    angs = [(i + 0.6 * (b / (2 * math.pi) * k - i)) * 2 * math.pi / k for i, b in enumerate(base)]
    convex = kind < 0.55
    pts = []
    for i, a in enumerate(angs):
        r = size if convex else size * (rng.uniform(0.35, 1.0) if i % 2 else rng.uniform(0.8, 1.0))
        pts.append((cx + r * math.cos(a), cy + r * math.sin(a)))
    return pts


def random_map(n: int, seed: int = 0, margin_mm: float = 10.0) -> tuple[Map, Point, Point]:
    """``(map, start, goal)``: ``n`` non-overlapping obstacles in a square of side
    ``SIDE_PER_SQRT_N * sqrt(n)`` mm, bounds 300 mm outside it, start at the lower-left corner
    and goal at the upper-right one."""
    rng = random.Random(1_000_003 * n + seed)
    side = SIDE_PER_SQRT_N * math.sqrt(max(n, 1))
    start = (0.0, 0.0)
    goal = (side, side)
    keep = START_GOAL_CLEAR + max(margin_mm - 10.0, 0.0)
    placed: list[tuple[float, float, float]] = []  # bounding circles
    obstacles = []
    tries = 0
    while len(obstacles) < n and tries < 200 * n:
        tries += 1
        size = rng.uniform(120.0, 330.0)
        cx, cy = rng.uniform(0, side), rng.uniform(0, side)
        if math.hypot(cx - start[0], cy - start[1]) < size + keep:
            continue
        if math.hypot(cx - goal[0], cy - goal[1]) < size + keep:
            continue
        # no overlap; gaps from 5 mm up, so some are narrower than the robot
        if any(math.hypot(cx - x, cy - y) < size + r + 5.0 for x, y, r in placed):
            continue
        placed.append((cx, cy, size))
        oid = str(len(obstacles))
        if rng.random() < 0.5:
            obstacles.append(CircleObstacle(oid, (cx, cy), size * rng.uniform(0.6, 1.0)))
        else:
            obstacles.append(PolygonObstacle(oid, tuple(_polygon(rng, cx, cy, size))))
    bounds = Bounds(-300.0, -300.0, side + 300.0, side + 300.0)
    return Map.build(obstacles, bounds=bounds, name=f"random-{n}-{seed}"), start, goal
