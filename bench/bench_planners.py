"""Planner benchmark: our four planners against a public visibility-graph planner.

    .venv/bin/python bench/bench_planners.py [--quick] [--sizes 10,20,40,80,160] [--seeds 3]
                                             [--pairs 3] [--sides 16] [--out FILE]

Requests
- the paper maps: every scenario of :func:`nav.scenarios.scenarios` and each of its goals,
  start (200, 0);
- seeded random maps (:func:`bench.maps.random_map`: disks and polygons, bounds) of each size
  in ``--sizes``, ``--seeds`` seeds per size and ``--pairs`` start/goal pairs per map: the
  generator's opposite corners plus seeded random pairs (clear of every obstacle by the robot
  radius + 40 mm, at least half the square's side apart).

Our planners (turning_point, free_segments, auto, optimal) are timed
- ``plan()``: :func:`nav.planning.plan`, the whole call (endpoint checks, planner, 5 mm
  sampling, validation), wall time around the call;
- ``compute``: the planner alone, ``make_planner(name, world).compute(start, goal)`` (not
  available for ``auto``, which is a policy in ``plan()``, not a planner class);
each *cold* (first query on a freshly built Map, so every per-map cache is empty and the time
includes the planner's preprocessing) and *warm* (the same query repeated on that Map). Each
cold figure is the median of ``--reps`` fresh maps, each warm figure the median of
``--warm-reps`` repeats. The garbage collector is off while a call is timed.

The peer is ``extremitypathfinder`` (``PolygonEnvironment``): its environment gets every
obstacle grown by R = robot radius + margin (70.4 + 10 mm) as a polygon that *contains* the
grown obstacle (so its path is also collision free): a circle of radius r becomes the regular
``--sides``-gon circumscribing the circle of radius r + R (turned so that an edge touches that
circle towards the nearest start or goal); a polygon P becomes the Minkowski sum of P and the
regular ``--sides``-gon circumscribing the disk of radius R (its edges lie between R and
R / cos(pi / sides) from P). The peer's paths are checked against the true obstacles. The grown obstacles are merged (shapely union) and cut out of a
boundary polygon: the map's bounds shrunk by R (what our planners use), or for unbounded maps
(the paper's) a box 1000 mm around everything, which cannot bind (a shortest path stays in the
convex hull of start, goal and obstacles). The peer's time is ``store()`` (which, in 2.7.x,
also runs ``prepare()``, the visibility graph) once per map, plus ``find_shortest_path()``
per request; building its input polygons is not counted. Since the peer's free space is
inside ours, its length can never be below the true shortest path: exact/peer <= 1 is expected,
and ``1 - cos(pi/sides)``-ish below 1 around arcs.

The peer's ``store()`` grows roughly quadratically with the number of polygon vertices (pure
Python/numpy without its optional numba extra): it runs on every map up to
``--peer-full-upto`` obstacles and on the first seed only above that, so the full run stays at a
few minutes. Prints one markdown report (and writes it to ``--out``). Units: mm, ms.
"""

from __future__ import annotations

import argparse
import gc
import math
import os
import platform
import random
import shlex
import statistics
import sys
import time
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import shapely  # noqa: E402
from shapely.geometry import LineString, Point as ShapelyPoint, Polygon as ShapelyPolygon, box  # noqa: E402
from shapely.geometry.polygon import orient  # noqa: E402

from nav.errors import PlanningError  # noqa: E402
from nav.planning import make_planner, plan  # noqa: E402
from nav.robot import KHEPERA_IV  # noqa: E402
from nav.scenarios import scenarios  # noqa: E402
from nav.world import CircleObstacle, Map  # noqa: E402

try:
    from bench.maps import random_map  # noqa: E402
except ImportError:  # pragma: no cover - the generator ships with the repo
    random_map = None

Point = tuple[float, float]
PLANNERS = ("turning_point", "free_segments", "auto", "optimal")
GREEDY = ("turning_point", "free_segments", "auto")
MARGIN_MM = 10.0
PAPER_START = (200.0, 0.0)
#: clearance (mm beyond the robot radius) required of the extra random start/goal points: the
#: margin plus what the peer's circumscribed polygons stick out (<= 8 mm for r + R = 410 mm,
#: 16 sides) plus spare
PAIR_CLEAR_MM = 40.0
#: exact/peer above 1 + this counts as "exact longer than the peer"
LENGTH_TOL = 1e-6


# --------------------------------------------------------------------------------------
# requests
# --------------------------------------------------------------------------------------
@dataclass
class MapCase:
    label: str  # "paper" or the obstacle count
    name: str
    world: Map
    pairs: list[tuple[Point, Point]]
    peer: bool  # run the peer on this map


@dataclass
class Rec:
    """One request's figures."""

    label: str
    map_name: str
    start: Point
    goal: Point
    status: dict = field(default_factory=dict)  # planner -> status
    reason: dict = field(default_factory=dict)
    strategy: dict = field(default_factory=dict)  # planner -> strategy ("auto": who produced the path)
    length: dict = field(default_factory=dict)  # planner -> mm (None when not ok)
    plan_cold: dict = field(default_factory=dict)  # planner -> ms
    plan_warm: dict = field(default_factory=dict)
    comp_cold: dict = field(default_factory=dict)
    comp_warm: dict = field(default_factory=dict)
    peer_ok: bool | None = None  # None: peer not run on this request
    peer_reason: str | None = None
    peer_length: float | None = None
    peer_store_ms: float | None = None
    peer_query_ms: float | None = None
    peer_clearance: float | None = None


def fresh(world: Map) -> Map:
    """The same map as a new object: every per-map cache (world.cache, planner caches keyed
    by the Map object) starts empty."""
    return Map.build(world.obstacles, bounds=world.bounds, name=world.name)


def paper_cases() -> list[MapCase]:
    out = []
    for name, sc in scenarios().items():
        out.append(MapCase("paper", name, sc.map, [(PAPER_START, tuple(g)) for g in sc.goals], True))
    return out


def _fallback_random_map(n: int, seed: int) -> tuple[Map, Point, Point]:  # pragma: no cover
    """Used only if bench/maps.py is missing: disks and triangles, no overlap, bounds."""
    from nav.world import Bounds, PolygonObstacle

    rng = random.Random(7919 * n + seed)
    side = 700.0 * math.sqrt(n)
    obs, placed = [], []
    for _ in range(200 * n):
        if len(obs) >= n:
            break
        s = rng.uniform(120, 330)
        cx, cy = rng.uniform(0, side), rng.uniform(0, side)
        if min(math.hypot(cx, cy), math.hypot(cx - side, cy - side)) < s + 110.4:
            continue
        if any(math.hypot(cx - x, cy - y) < s + r + 5 for x, y, r in placed):
            continue
        placed.append((cx, cy, s))
        if rng.random() < 0.5:
            obs.append(CircleObstacle(str(len(obs)), (cx, cy), s * rng.uniform(0.6, 1.0)))
        else:
            a0 = rng.uniform(0, 2 * math.pi)
            pts = tuple((cx + s * math.cos(a0 + k * 2.1), cy + s * math.sin(a0 + k * 2.1)) for k in range(3))
            obs.append(PolygonObstacle(str(len(obs)), pts))
    b = Bounds(-300.0, -300.0, side + 300.0, side + 300.0)
    return Map.build(obs, bounds=b, name=f"random-{n}-{seed}"), (0.0, 0.0), (side, side)


def _random_pairs(world: Map, corner_pair: tuple[Point, Point], k: int, seed: int) -> list[tuple[Point, Point]]:
    """The generator's corner pair plus k - 1 seeded random pairs of well-clear points."""
    pairs = [corner_pair]
    if k <= 1:
        return pairs
    (x0, y0), (x1, y1) = corner_pair
    lo_x, hi_x = min(x0, x1), max(x0, x1)
    lo_y, hi_y = min(y0, y1), max(y0, y1)
    side = max(hi_x - lo_x, hi_y - lo_y)
    rng = random.Random(424_242 + 31 * seed + len(world.obstacles))
    R_r = KHEPERA_IV.radius_mm

    def clear_point() -> Point | None:
        for _ in range(2000):
            p = (rng.uniform(lo_x, hi_x), rng.uniform(lo_y, hi_y))
            if world.point_clearance(p, R_r)[0] >= PAIR_CLEAR_MM:
                return p
        return None

    for _ in range(50 * k):
        if len(pairs) >= k:
            break
        s, g = clear_point(), clear_point()
        if s is None or g is None:
            break
        if math.dist(s, g) >= 0.5 * side:
            pairs.append((s, g))
    return pairs


def random_cases(sizes: list[int], seeds: int, pairs: int, peer_full_upto: int) -> list[MapCase]:
    gen = random_map or _fallback_random_map
    out = []
    for n in sizes:
        for seed in range(seeds):
            world, s, g = gen(n, seed)
            prs = _random_pairs(world, ((float(s[0]), float(s[1])), (float(g[0]), float(g[1]))), pairs, seed)
            out.append(MapCase(str(n), world.name, world, prs, n <= peer_full_upto or seed == 0))
    return out


# --------------------------------------------------------------------------------------
# our planners
# --------------------------------------------------------------------------------------
def _timed(fn):
    gc.disable()
    try:
        t0 = time.perf_counter()
        out = fn()
        t = (time.perf_counter() - t0) * 1e3
    finally:
        gc.enable()
    return out, t


def _compute(name: str, world: Map, s: Point, g: Point):
    try:
        return make_planner(name, world, KHEPERA_IV, MARGIN_MM).compute(s, g)
    except PlanningError as e:
        return e


def run_ours(case: MapCase, reps: int, warm_reps: int) -> list[Rec]:
    recs = []
    for s, g in case.pairs:
        rec = Rec(case.label, case.name, s, g)
        for name in PLANNERS:
            cold, res = [], None
            w = case.world
            for _ in range(max(1, reps)):
                w = fresh(case.world)
                r, t = _timed(lambda: plan(w, s, g, name, KHEPERA_IV, MARGIN_MM))
                res = res or r
                cold.append(t)
            warm = [_timed(lambda: plan(w, s, g, name, KHEPERA_IV, MARGIN_MM))[1] for _ in range(max(1, warm_reps))]
            rec.status[name] = res.status
            rec.reason[name] = res.reason
            rec.strategy[name] = res.strategy or name
            rec.length[name] = res.length_mm if res.ok else None
            rec.plan_cold[name] = statistics.median(cold)
            rec.plan_warm[name] = statistics.median(warm)
            if name == "auto":
                continue
            cold = []
            for _ in range(max(1, reps)):
                w = fresh(case.world)
                cold.append(_timed(lambda: _compute(name, w, s, g))[1])
            warm = [_timed(lambda: _compute(name, w, s, g))[1] for _ in range(max(1, warm_reps))]
            rec.comp_cold[name] = statistics.median(cold)
            rec.comp_warm[name] = statistics.median(warm)
        recs.append(rec)
    return recs


# --------------------------------------------------------------------------------------
# the peer
# --------------------------------------------------------------------------------------
def _ngon(cx: float, cy: float, radius: float, sides: int, phase: float) -> np.ndarray:
    """Vertices of the regular ``sides``-gon circumscribing the circle (cx, cy, radius); the
    edge between vertices -1 and 0 touches the circle at angle ``phase``."""
    a = phase + (np.arange(sides) + 0.5) * (2.0 * math.pi / sides)
    rv = radius / math.cos(math.pi / sides)
    return np.column_stack([cx + rv * np.cos(a), cy + rv * np.sin(a)])


def grown_polygons(world: Map, R: float, sides: int, pts: list[Point]) -> list:
    """Every obstacle grown by R as a polygon containing the exact grown shape.

    A circle (c, r) gives the regular ``sides``-gon circumscribing the circle (c, r + R), turned
    so that an edge's tangent point faces the nearest request endpoint (the polygon then sticks
    out least towards start and goal). A polygon P gives the Minkowski sum P + Q with Q the
    regular ``sides``-gon circumscribing the circle (0, R): the union of P and, for each edge
    [a, b], the convex hull of (a + Q) and (b + Q). Q contains the disk of radius R, so the sum
    contains P grown by R; its edges lie between R and R / cos(pi / sides) from P."""
    P = np.asarray(pts, dtype=float) if pts else np.zeros((0, 2))
    q = _ngon(0.0, 0.0, R, sides, 0.0)
    out = []
    for ob in world.obstacles:
        if isinstance(ob, CircleObstacle):
            cx, cy = ob.center
            phase = 0.0
            if len(P):
                d = np.hypot(P[:, 0] - cx, P[:, 1] - cy)
                k = int(np.argmin(d))
                phase = math.atan2(P[k, 1] - cy, P[k, 0] - cx)  # an edge's normal
            out.append(ShapelyPolygon(_ngon(cx, cy, ob.radius + R, sides, phase)))
        else:
            v = np.asarray(ob.points, dtype=float)
            parts = [ShapelyPolygon(v)]
            for i in range(len(v)):
                a, b = v[i], v[(i + 1) % len(v)]
                parts.append(shapely.MultiPoint(np.vstack([a + q, b + q])).convex_hull)
            out.append(shapely.unary_union(parts))
    return out


def peer_free_space(world: Map, R: float, sides: int, pts: list[Point]):
    """The peer's free space as shapely geometry: boundary minus the grown obstacles."""
    holes = grown_polygons(world, R, sides, pts)
    grown = shapely.unary_union(holes) if holes else None
    if world.bounds is not None:
        b = world.bounds
        boundary = box(b.xmin + R, b.ymin + R, b.xmax - R, b.ymax - R)
    else:
        geoms = [ShapelyPoint(p) for p in pts] + ([grown] if grown is not None else [])
        x0, y0, x1, y1 = shapely.GeometryCollection(geoms).bounds
        boundary = box(x0 - 1000.0, y0 - 1000.0, x1 + 1000.0, y1 + 1000.0)
    free = boundary.difference(grown) if grown is not None else boundary
    return free.simplify(0.0)  # drop collinear vertices left by the unions


def run_peer(case: MapCase, recs: list[Rec], sides: int) -> None:
    from extremitypathfinder import PolygonEnvironment

    R = KHEPERA_IV.radius_mm + MARGIN_MM
    pts = [p for pair in case.pairs for p in pair]
    free = peer_free_space(case.world, R, sides, pts)
    comps = list(free.geoms) if free.geom_type == "MultiPolygon" else [free]
    # one environment per connected component that holds a start (usually one)
    envs: dict[int, tuple[object, float]] = {}
    for rec in recs:
        sp, gp = ShapelyPoint(rec.start), ShapelyPoint(rec.goal)
        ci = next((i for i, c in enumerate(comps) if c.covers(sp)), None)
        if ci is None:
            rec.peer_ok, rec.peer_reason = False, "start inside the peer's grown obstacles"
            continue
        if not comps[ci].covers(gp):
            rec.peer_ok, rec.peer_reason = False, "goal not in the start's free component"
            rec.peer_store_ms = envs[ci][1] if ci in envs else None
            continue
        if ci not in envs:
            poly = orient(comps[ci], 1.0)  # exterior counter-clockwise, holes clockwise
            ext = list(poly.exterior.coords)[:-1]
            holes = [list(r.coords)[:-1] for r in poly.interiors]
            env = PolygonEnvironment()
            _, t_store = _timed(lambda: env.store(ext, holes, validate=False))
            if not getattr(env, "prepared", True):  # older/newer APIs: store() may not prepare
                _, t_prep = _timed(env.prepare)
                t_store += t_prep
            envs[ci] = (env, t_store)
        env, t_store = envs[ci]
        try:
            (path, length), t_q = _timed(lambda: env.find_shortest_path(rec.start, rec.goal))
        except Exception as e:  # the peer's own input checks
            rec.peer_ok, rec.peer_reason = False, f"{type(e).__name__}: {e}"
            continue
        rec.peer_store_ms, rec.peer_query_ms = t_store, t_q
        if not path or length is None:
            rec.peer_ok, rec.peer_reason = False, "no path"
            continue
        rec.peer_ok, rec.peer_length = True, float(length)
        line = LineString(path) if len(path) > 1 else ShapelyPoint(path[0])
        c, _ = case.world.clearance(line, KHEPERA_IV.radius_mm)
        bc = case.world.bounds_clearance(np.asarray(path, dtype=float), KHEPERA_IV.radius_mm)
        rec.peer_clearance = min(c, bc)


# --------------------------------------------------------------------------------------
# report
# --------------------------------------------------------------------------------------
def _med(v):
    return statistics.median(v) if v else float("nan")


def _f(x, nd=2):
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "—"
    if abs(x) >= 1000:
        return f"{x:,.0f}"
    if abs(x) >= 100:
        return f"{x:.0f}"
    if abs(x) >= 10:
        return f"{x:.1f}"
    return f"{x:.{nd}f}"


def _r(x):
    return "—" if x is None or math.isnan(x) else f"{x:.5f}"


def _labels(recs: list[Rec]) -> list[str]:
    out = []
    for r in recs:
        if r.label not in out:
            out.append(r.label)
    return out


def _label_title(label: str, recs: list[Rec], peer_only: bool = False) -> str:
    maps = {r.map_name for r in recs if r.label == label and (not peer_only or r.peer_ok is not None)}
    if label == "paper":
        return f"paper ({len(maps)} maps)"
    return f"{label} obst. ({len(maps)} maps)"


def machine_lines(argv: list[str]) -> list[str]:
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        nproc = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover
        nproc = os.cpu_count()
    pk = []
    for p in ("khepera-nav", "numpy", "shapely", "extremitypathfinder", "networkx", "numba"):
        try:
            pk.append(f"{p} {metadata.version(p)}")
        except metadata.PackageNotFoundError:
            pk.append(f"{p} (not installed)")
    py = sys.executable
    try:
        py = os.path.relpath(py)
    except ValueError:  # pragma: no cover
        pass
    return [
        f"- command: `{shlex.join([py, *argv])}`",
        f"- machine: {nproc} CPUs (nproc), {cpu}; {platform.system()} {platform.release()}",
        f"- python {platform.python_version()} ({platform.python_implementation()}); " + ", ".join(pk),
    ]


def report(recs: list[Rec], args, argv: list[str], elapsed_s: float) -> str:
    L: list[str] = []
    L.append("# Planner benchmark")
    L.append("")
    L += machine_lines(argv)
    n_maps = len({r.map_name for r in recs})
    L.append(
        f"- {len(recs)} requests on {n_maps} maps; margin {MARGIN_MM:g} mm, robot radius {KHEPERA_IV.radius_mm:g} mm; "
        f"random maps: sizes {args.sizes}, {args.seeds} seed(s), {args.pairs} start/goal pair(s) per map; "
        f"cold = median of {args.reps} fresh Map(s), warm = median of {args.warm_reps} repeats; "
        f"peer: {args.sides} sides per circle, run on every map up to {args.peer_full_upto} obstacles and on "
        f"seed 0 above; total run {elapsed_s:.0f} s"
    )
    L.append("")
    labels = _labels(recs)

    # --- table 1: our planners -----------------------------------------------------------
    L.append("## Our planners: success and planning time (ms)")
    L.append("")
    L.append(
        "`plan()` = the whole call (checks, planner, 5 mm sampling, validation); `compute` = "
        "`make_planner(name, world).compute(start, goal)` alone. cold = first query on a freshly "
        "built Map (includes per-map preprocessing); warm = the same query again on that Map."
    )
    L.append("")
    L.append(
        "| maps | planner | requests | ok | not ok (status: count) | plan() cold median | plan() cold max "
        "| plan() warm median | compute cold median | compute cold max | compute warm median |"
    )
    L.append("|---|---|---:|---:|---|---:|---:|---:|---:|---:|---:|")
    for lab in labels:
        rs = [r for r in recs if r.label == lab]
        for name in PLANNERS:
            ok = sum(r.status[name] == "ok" for r in rs)
            bad: dict[str, int] = {}
            for r in rs:
                if r.status[name] != "ok":
                    key = f"{r.status[name]} ({r.reason[name].split(' ')[0] if r.reason[name] else '?'})"
                    key = r.status[name] if r.status[name] == "unsafe" else key
                    bad[key] = bad.get(key, 0) + 1
            pc = [r.plan_cold[name] for r in rs]
            pw = [r.plan_warm[name] for r in rs]
            cc = [r.comp_cold[name] for r in rs if name in r.comp_cold]
            cw = [r.comp_warm[name] for r in rs if name in r.comp_warm]
            L.append(
                f"| {_label_title(lab, recs)} | {name} | {len(rs)} | {ok}/{len(rs)} ({100 * ok / len(rs):.0f} %) | "
                f"{', '.join(f'{k}: {v}' for k, v in sorted(bad.items())) or '—'} | {_f(_med(pc))} | {_f(max(pc))} | "
                f"{_f(_med(pw))} | {_f(_med(cc))} | {_f(max(cc) if cc else None)} | {_f(_med(cw))} |"
            )
    L.append("")

    # --- table 2: exact vs peer ----------------------------------------------------------
    L.append("## Exact planner (`optimal`) vs extremitypathfinder")
    L.append("")
    L.append(
        "Per request: peer time = `store()` (with its visibility-graph preprocessing) of the map + "
        "`find_shortest_path()`; exact time = cold `plan()` (fresh Map: includes our preprocessing, "
        "sampling and validation). Speed ratio = peer / exact, also against the exact `compute` alone. "
        "Length ratio = exact / peer over requests both solved. Peer clearance = smallest distance "
        "from the robot's disk along the peer's path to the true obstacles and bounds (should be >= "
        f"the {MARGIN_MM:g} mm margin)."
    )
    L.append("")
    L.append(
        "| maps | requests with peer | peer ok | exact ok | peer store median | peer query median "
        "| peer store+query median | peer store+query max | exact plan() cold median | exact plan() cold max "
        "| speed ratio median (min) | speed ratio vs compute median | length exact/peer median | min | max "
        "| peer min clearance |"
    )
    L.append("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for lab in labels:
        rs = [r for r in recs if r.label == lab and r.peer_ok is not None]
        if not rs:
            continue
        pk = [r for r in rs if r.peer_ok]
        eok = sum(r.status["optimal"] == "ok" for r in rs)
        both = [r for r in pk if r.status["optimal"] == "ok"]
        tot = [r.peer_store_ms + r.peer_query_ms for r in pk]
        sr = [(r.peer_store_ms + r.peer_query_ms) / r.plan_cold["optimal"] for r in both]
        src = [(r.peer_store_ms + r.peer_query_ms) / r.comp_cold["optimal"] for r in both]
        lr = [r.length["optimal"] / r.peer_length for r in both if r.peer_length > 0]
        ec = [r.plan_cold["optimal"] for r in rs]
        L.append(
            f"| {_label_title(lab, recs, True)} | {len(rs)} | {len(pk)}/{len(rs)} | {eok}/{len(rs)} | "
            f"{_f(_med([r.peer_store_ms for r in pk]))} | {_f(_med([r.peer_query_ms for r in pk]))} | "
            f"{_f(_med(tot))} | {_f(max(tot) if tot else None)} | {_f(_med(ec))} | {_f(max(ec))} | "
            f"{_f(_med(sr), 1)} ({_f(min(sr) if sr else None, 1)}) | {_f(_med(src), 1)} | "
            f"{_r(_med(lr))} | {_r(min(lr) if lr else float('nan'))} | {_r(max(lr) if lr else float('nan'))} | "
            f"{_f(min(r.peer_clearance for r in pk) if pk else None)} |"
        )
    L.append("")

    # --- table 3: greedy vs exact ---------------------------------------------------------
    L.append("## Paper strategies vs exact: path length")
    L.append("")
    L.append(
        "Length ratio = planner / optimal over requests both solved with status ok (> 1: the greedy "
        "path is longer). A ratio slightly below 1 is possible: the greedy planners keep only part "
        "of the margin at their hull approximations (validation needs clearance >= 0, not >= margin)."
    )
    L.append("")
    L.append(
        "| maps | planner | both ok | length ratio median | min | max | shorter than exact | > 1 % longer "
        "| > 10 % longer | auto's path from |"
    )
    L.append("|---|---|---:|---:|---:|---:|---:|---:|---:|---|")
    for lab in labels:
        rs = [r for r in recs if r.label == lab]
        for name in GREEDY:
            both = [r for r in rs if r.length[name] is not None and r.length["optimal"]]
            lr = [r.length[name] / r.length["optimal"] for r in both]
            src = "—"
            if name == "auto":
                cnt: dict[str, int] = {}
                for r in rs:
                    if r.status[name] == "ok":
                        cnt[r.strategy[name]] = cnt.get(r.strategy[name], 0) + 1
                src = ", ".join(f"{k}: {v}" for k, v in sorted(cnt.items())) or "—"
            L.append(
                f"| {_label_title(lab, recs)} | {name} | {len(both)}/{len(rs)} | {_r(_med(lr))} | "
                f"{_r(min(lr) if lr else float('nan'))} | {_r(max(lr) if lr else float('nan'))} | "
                f"{sum(x < 1 - 1e-9 for x in lr)} | {sum(x > 1.01 for x in lr)} | {sum(x > 1.10 for x in lr)} | {src} |"
            )
    L.append("")

    # --- targets ---------------------------------------------------------------------------
    L.append("## Targets")
    L.append("")
    paper = [r for r in recs if r.label == "paper"]
    if paper:
        for name in ("turning_point", "free_segments", "auto"):
            pc = _med([r.plan_cold[name] for r in paper])
            pw = _med([r.plan_warm[name] for r in paper])
            cc = _med([r.comp_cold[name] for r in paper if name in r.comp_cold])
            cw = _med([r.comp_warm[name] for r in paper if name in r.comp_warm])
            verdict = "met" if pc < 1.0 else ("met warm only" if pw < 1.0 else "NOT met")
            L.append(
                f"- paper strategy `{name}` under 1 ms median on the paper maps: {verdict} — plan() cold "
                f"{_f(pc)} ms, warm {_f(pw)} ms; compute cold {_f(cc)} ms, warm {_f(cw)} ms"
            )
    with_peer = [r for r in recs if r.peer_ok and r.status["optimal"] == "ok"]
    longer = [r for r in with_peer if r.length["optimal"] > r.peer_length * (1 + LENGTH_TOL)]
    L.append(
        f"- exact no longer than the peer: {'met' if not longer else 'NOT met'} on "
        f"{len(with_peer) - len(longer)}/{len(with_peer)} requests both solved"
        + (f" (max ratio {max(r.length['optimal'] / r.peer_length for r in longer):.6f})" if longer else "")
    )
    slow = [
        r for r in with_peer if (r.peer_store_ms + r.peer_query_ms) / r.plan_cold["optimal"] < 50.0
    ]
    for lab in labels:
        rs = [r for r in with_peer if r.label == lab]
        if rs:
            m = _med([(r.peer_store_ms + r.peer_query_ms) / r.plan_cold["optimal"] for r in rs])
            L.append(
                f"- exact >= 50x faster than peer store+query, {_label_title(lab, recs, True)}: "
                f"{'met' if m >= 50 else 'NOT met'} (median {m:.0f}x, "
                f"{sum(1 for r in rs if r in slow)}/{len(rs)} requests below 50x)"
            )
    L.append("")

    # --- problems --------------------------------------------------------------------------
    L.append("## Problems")
    L.append("")
    probs = []
    for r in longer:
        probs.append(
            f"- exact longer than peer: {r.map_name} {_pt(r.start)} -> {_pt(r.goal)}: "
            f"{r.length['optimal']:.3f} vs {r.peer_length:.3f} mm (ratio {r.length['optimal'] / r.peer_length:.6f})"
        )
    for r in recs:
        if r.status["optimal"] != "ok":
            probs.append(
                f"- exact failed: {r.map_name} {_pt(r.start)} -> {_pt(r.goal)}: {r.status['optimal']} "
                f"({r.reason['optimal']}); peer: {'ok' if r.peer_ok else (r.peer_reason or 'not run')}"
            )
        if r.status["auto"] != "ok":
            probs.append(
                f"- auto failed: {r.map_name} {_pt(r.start)} -> {_pt(r.goal)}: {r.status['auto']} ({r.reason['auto']})"
            )
        if r.peer_ok is False:
            probs.append(
                f"- peer failed: {r.map_name} {_pt(r.start)} -> {_pt(r.goal)}: {r.peer_reason}; "
                f"exact: {r.status['optimal']}"
            )
        if r.peer_ok and r.peer_clearance is not None and r.peer_clearance < MARGIN_MM - 1e-6:
            probs.append(
                f"- peer path closer than the margin: {r.map_name} {_pt(r.start)} -> {_pt(r.goal)}: "
                f"clearance {r.peer_clearance:.3f} mm"
            )
    for r in slow:
        probs.append(
            f"- exact < 50x faster than peer: {r.map_name} {_pt(r.start)} -> {_pt(r.goal)}: peer "
            f"{r.peer_store_ms + r.peer_query_ms:.1f} ms vs exact {r.plan_cold['optimal']:.2f} ms"
        )
    L += probs or ["- none"]
    L.append("")
    return "\n".join(L)


def _pt(p: Point) -> str:
    return f"({p[0]:.0f}, {p[1]:.0f})"


# --------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv if argv is None else argv)
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default=None, help="random map sizes, comma separated (default 10,20,40,80,160)")
    ap.add_argument("--seeds", type=int, default=None, help="seeds per size (default 3)")
    ap.add_argument("--pairs", type=int, default=None, help="start/goal pairs per random map (default 3)")
    ap.add_argument("--reps", type=int, default=None, help="fresh maps per cold timing (default 3)")
    ap.add_argument("--warm-reps", type=int, default=None, help="repeats per warm timing (default 5)")
    ap.add_argument("--sides", type=int, default=16, help="sides of the peer's circle polygons (multiple of 4)")
    ap.add_argument(
        "--peer-full-upto", type=int, default=None,
        help="run the peer on every seed up to this size, on seed 0 only above (default 40)",
    )
    ap.add_argument("--no-peer", action="store_true", help="skip extremitypathfinder")
    ap.add_argument("--no-paper", action="store_true", help="skip the paper maps")
    ap.add_argument("--quick", action="store_true", help="~30 s run: sizes 10,20,40, 1 seed, 2 pairs, 1 rep")
    ap.add_argument("--out", default=None, help="also write the markdown report to this file")
    args = ap.parse_args(argv[1:])
    q = args.quick
    args.sizes = args.sizes or ("10,20,40" if q else "10,20,40,80,160")
    args.seeds = args.seeds if args.seeds is not None else (1 if q else 3)
    args.pairs = args.pairs if args.pairs is not None else (2 if q else 3)
    args.reps = args.reps if args.reps is not None else (1 if q else 3)
    args.warm_reps = args.warm_reps if args.warm_reps is not None else (3 if q else 5)
    args.peer_full_upto = args.peer_full_upto if args.peer_full_upto is not None else 40
    if args.sides < 4 or args.sides % 4:
        ap.error("--sides must be a multiple of 4, >= 4")
    sizes = [int(x) for x in args.sizes.split(",") if x.strip()]

    t_start = time.perf_counter()
    cases = ([] if args.no_paper else paper_cases()) + random_cases(sizes, args.seeds, args.pairs, args.peer_full_upto)
    # warm-up: imports and first-call overheads out of the timings
    w0 = paper_cases()[0]
    for name in PLANNERS:
        plan(fresh(w0.world), w0.pairs[0][0], w0.pairs[0][1], name)
    recs: list[Rec] = []
    for case in cases:
        t0 = time.perf_counter()
        rs = run_ours(case, args.reps, args.warm_reps)
        t1 = time.perf_counter()
        if case.peer and not args.no_peer:
            run_peer(case, rs, args.sides)
        t2 = time.perf_counter()
        print(
            f"[{time.perf_counter() - t_start:6.1f} s] {case.name}: {len(rs)} requests, ours {t1 - t0:.1f} s"
            + (f", peer {t2 - t1:.1f} s" if case.peer and not args.no_peer else ""),
            file=sys.stderr,
            flush=True,
        )
        recs.extend(rs)
    md = report(recs, args, argv, time.perf_counter() - t_start)
    print(md)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(md + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
