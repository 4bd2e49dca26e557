"""A busy World document for the loop benchmarks (issue 12): a 10 x 4 m hall, a straight route
along its middle, rows of small unknown posts beside the route (what the robot's sensors turn into
many clusters) and 10 movers (7 walking beside the route, 3 crossing it). Units: mm, mm/s, s."""

from __future__ import annotations

import random

LENGTH_MM = 10000.0
WIDTH_MM = 4000.0
ROUTE_Y_MM = 2000.0
START = (300.0, ROUTE_Y_MM, 0.0)
GOAL = (9700.0, ROUTE_Y_MM)


def busy_world(n_movers: int = 10, rows=(450.0, 800.0), spacing_mm: float = 330.0, post_radius_mm: float = 40.0,
               seed: int = 1, crossing: int = 3) -> dict:
    """The World document: posts in ``rows`` (lateral offsets from the route, both sides) every
    ``spacing_mm`` (jittered), ``n_movers`` movers of which ``crossing`` walk across the route."""
    rng = random.Random(seed)
    obstacles = []
    k = 0
    for off in rows:
        for side in (-1.0, 1.0):
            x = 700.0 + rng.uniform(0.0, spacing_mm)
            while x < LENGTH_MM - 500.0:
                y = ROUTE_Y_MM + side * (off + rng.uniform(-40.0, 40.0))
                obstacles.append({"id": f"post{k}", "kind": "circle", "center": [round(x, 1), round(y, 1)],
                                  "radius": post_radius_mm})
                k += 1
                x += spacing_mm + rng.uniform(-40.0, 40.0)
    movers = []
    for i in range(n_movers):
        if i < crossing:
            x = 2500.0 + i * 2500.0
            path = [[x, 300.0], [x + 200.0, WIDTH_MM - 300.0]]
            speed = 80.0
        else:
            side = 1.0 if i % 2 else -1.0
            y = ROUTE_Y_MM + side * 1300.0
            x0 = 500.0 + (i - crossing) * 1200.0
            path = [[x0, y], [min(x0 + 2500.0, LENGTH_MM - 300.0), y]]
            speed = 120.0
        movers.append({"id": f"m{i}", "radius": 100, "path": path, "speed_mm_s": speed, "mode": "bounce",
                       "start_delay_s": 0.0, "yield": True})
    return {"name": "busy-hall", "bounds": {"xmin": 0, "ymin": 0, "xmax": LENGTH_MM, "ymax": WIDTH_MM},
            "obstacles": obstacles, "movers": movers}
