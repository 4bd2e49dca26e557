"""Geometry helpers for the planners: oriented tangents, endpoints, first obstacle hit.

Conventions: an *oriented circle* (centre c, radius rho >= 0, orientation sigma) is traversed
counter-clockwise when sigma = +1 and clockwise when sigma = -1; a point is a circle of radius 0.
Units: mm, rad. Pure functions on numbers and :class:`nav.world.Map`; no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from shapely.geometry import LineString, Point as ShapelyPoint, Polygon as ShapelyPolygon

from nav.segments import Arc, Line, Segment
from nav.world import CircleObstacle, Map, PolygonObstacle

Point = tuple[float, float]
TWO_PI = 2.0 * math.pi


@dataclass(frozen=True, slots=True)
class OrientedCircle:
    center: Point
    radius: float
    sigma: int  # +1 counter-clockwise, -1 clockwise (ignored when radius == 0)


def _perp(u: tuple[float, float]) -> tuple[float, float]:
    return (-u[1], u[0])


def oriented_tangent(a: OrientedCircle, b: OrientedCircle) -> tuple[Point, Point] | None:
    """The common tangent leaving ``a`` and arriving on ``b``, both in their orientation.

    Returns (point on a, point on b), or None when no such tangent exists (one circle inside
    the other for that kind of tangent). Derivation: with travel direction u, the tangent points
    are c + rho * n with n = -sigma * perp(u); requiring (T_b - T_a) parallel to u gives
    D . perp(u) = sigma_b rho_b - sigma_a rho_a =: k with D = c_b - c_a, so
    theta_u = angle(D) - asin(k / |D|)."""
    dx, dy = b.center[0] - a.center[0], b.center[1] - a.center[1]
    d = math.hypot(dx, dy)
    sa = a.sigma if a.radius > 0 else 0
    sb = b.sigma if b.radius > 0 else 0
    k = sb * b.radius - sa * a.radius
    if d <= 1e-12 or abs(k) > d:
        return None
    th = math.atan2(dy, dx) - math.asin(k / d)
    u = (math.cos(th), math.sin(th))
    p = _perp(u)
    ta = (a.center[0] - sa * a.radius * p[0], a.center[1] - sa * a.radius * p[1])
    tb = (b.center[0] - sb * b.radius * p[0], b.center[1] - sb * b.radius * p[1])
    return ta, tb


def arc_between(c: OrientedCircle, p_in: Point, p_out: Point) -> Arc:
    """The arc of ``c`` from ``p_in`` to ``p_out`` in the circle's orientation."""
    a0 = math.atan2(p_in[1] - c.center[1], p_in[0] - c.center[0])
    a1 = math.atan2(p_out[1] - c.center[1], p_out[0] - c.center[0])
    sweep = (c.sigma * (a1 - a0)) % TWO_PI
    if sweep > TWO_PI - 1e-9:
        sweep = 0.0
    return Arc(c.center, c.radius, a0, c.sigma * sweep)


def chain(start: Point, circles: list[OrientedCircle], goal: Point) -> list[Segment] | None:
    """Lines and arcs from ``start`` around each oriented circle in turn to ``goal``.

    None when a tangent does not exist."""
    nodes = [OrientedCircle(start, 0.0, 1)] + list(circles) + [OrientedCircle(goal, 0.0, 1)]
    tangents = []
    for a, b in zip(nodes, nodes[1:]):
        t = oriented_tangent(a, b)
        if t is None:
            return None
        tangents.append(t)
    segs: list[Segment] = []
    for i, (ta, tb) in enumerate(tangents):
        if i > 0:
            arc = arc_between(nodes[i], tangents[i - 1][1], ta)
            if arc.length > 1e-9:
                segs.append(arc)
        if math.hypot(tb[0] - ta[0], tb[1] - ta[1]) > 1e-9:
            segs.append(Line(ta, tb))
    if not segs:
        segs.append(Line(start, goal))
    return segs


def taut_chain(start: Point, circles: list[OrientedCircle], goal: Point) -> tuple[list[Segment], list[OrientedCircle]] | None:
    """:func:`chain`, after dropping every circle the string would wrap the wrong way
    (an arc of more than pi: the path would loop around it), until none is left."""
    circles = list(circles)
    while True:
        segs = chain(start, circles, goal)
        if segs is None:
            return None
        bad = None
        arcs = [s for s in segs if isinstance(s, Arc)]
        for c in circles:
            for a in arcs:
                if a.center == c.center and abs(a.sweep) > math.pi:
                    bad = c
                    break
            if bad is not None:
                break
        if bad is None:
            return segs, circles
        circles.remove(bad)


def exit_point(c: OrientedCircle | None, start: Point, goal: Point) -> Point | None:
    """Where a path around ``c`` leaves it toward ``goal`` (``start`` when c is None)."""
    if c is None:
        return start
    t = oriented_tangent(c, OrientedCircle(goal, 0.0, 1))
    return None if t is None else t[0]


# -- endpoints ------------------------------------------------------------------------
def _bearing(q: Point, p: Point, ref_dir: float) -> float:
    b = math.atan2(q[1] - p[1], q[0] - p[0]) - ref_dir
    return (b + math.pi) % TWO_PI - math.pi


def circle_step(radius: float, sagitta_mm: float) -> float:
    """Largest angle (rad) between two turning points on a circle of ``radius`` such that the
    chord between them stays within ``sagitta_mm`` of the arc."""
    s = min(max(sagitta_mm, 1e-3), radius)
    return 2.0 * math.acos(1.0 - s / radius)


def group_hull(obstacles, sagitta_mm: float, max_vertices_per_circle: int = 256) -> np.ndarray:
    """Counter-clockwise convex-hull vertices (N, 2) of a group of obstacles.

    Circles are represented by a circumscribed regular polygon whose vertices lie at most
    ``sagitta_mm`` outside the circle: the hull's edges never enter an obstacle, and every
    vertex is within ``sagitta_mm`` of a true obstacle boundary."""
    pts: list[np.ndarray] = []
    for ob in obstacles:
        if isinstance(ob, CircleObstacle):
            n = int(math.ceil(TWO_PI / circle_step(ob.radius, sagitta_mm)))
            n = min(max(n, 8), max_vertices_per_circle)
            a = np.linspace(0.0, TWO_PI, n, endpoint=False)
            rv = ob.radius / math.cos(math.pi / n)  # circumscribed: no edge enters the circle
            pts.append(np.column_stack([ob.center[0] + rv * np.cos(a), ob.center[1] + rv * np.sin(a)]))
        else:
            pts.append(np.asarray(ob.points, dtype=float))
    return convex_hull_ccw(np.vstack(pts))


def _drop_inner(pts: np.ndarray) -> np.ndarray:
    """``pts`` without the points strictly inside the polygon of its extreme points in x, y,
    x + y and x - y (Akl-Toussaint): they can be no hull vertex, so the hull is the same; the
    monotone chain then loops over far fewer points (a group of overlapping circles)."""
    x, y = pts[:, 0], pts[:, 1]
    keys = (x, x + y, y, y - x, -x, -x - y, -y, x - y)  # counter-clockwise directions
    poly = [pts[int(np.argmax(k))] for k in keys]
    poly = [q for i, q in enumerate(poly) if i == 0 or not np.array_equal(q, poly[i - 1])]
    if len(poly) > 1 and np.array_equal(poly[0], poly[-1]):
        poly.pop()
    if len(poly) < 3:
        return pts
    inside = np.ones(len(pts), dtype=bool)
    for i in range(len(poly)):
        a, b = poly[i], poly[(i + 1) % len(poly)]
        # strictly left of every edge of the (counter-clockwise, convex) extreme polygon
        inside &= (b[0] - a[0]) * (y - a[1]) - (b[1] - a[1]) * (x - a[0]) > 1e-9
    return pts[~inside]


def convex_hull_ccw(points: np.ndarray) -> np.ndarray:
    """Andrew's monotone chain: hull vertices in counter-clockwise order, no collinear ones."""
    pts = np.round(points, 9)
    if len(pts) > 16:
        pts = _drop_inner(pts)
    pts = np.unique(pts, axis=0)
    if len(pts) <= 2:
        return pts

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list = []
    for q in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], q) <= 0:
            lower.pop()
        lower.append(tuple(q))
    upper: list = []
    for q in pts[::-1]:
        while len(upper) >= 2 and cross(upper[-2], upper[-1], q) <= 0:
            upper.pop()
        upper.append(tuple(q))
    return np.array(lower[:-1] + upper[:-1], dtype=float)


def silhouette(hull: np.ndarray, p: Point, danger_radius: float = 0.0) -> tuple[tuple[int, Point], tuple[int, Point]] | None:
    """The two endpoints of a group (given by its hull vertices) seen from ``p``: the vertices of
    smallest and largest bearing.

    With ``danger_radius`` R_D > 0 the bearings are those of the tangents from ``p`` to the
    dangerous circles (radius R_D) at the vertices, so that the straight leg to the chosen
    dangerous circle keeps R_D from the vertex. Bearings are measured from the direction of the
    hull's centroid. Returns ((index, vertex) lowest, (index, vertex) highest), or None when
    ``p`` lies inside the hull."""
    c = hull.mean(axis=0)
    ref = math.atan2(c[1] - p[1], c[0] - p[0])
    d = np.hypot(hull[:, 0] - p[0], hull[:, 1] - p[1])
    b = np.arctan2(hull[:, 1] - p[1], hull[:, 0] - p[0]) - ref
    b = (b + math.pi) % TWO_PI - math.pi
    if danger_radius > 0.0:
        a = np.arcsin(np.clip(danger_radius / np.maximum(d, 1e-9), 0.0, 1.0))
        a[d <= danger_radius] = 0.0
    else:
        a = np.zeros_like(b)
    lo, hi = int(np.argmin(b - a)), int(np.argmax(b + a))
    if (b + a)[hi] - (b - a)[lo] >= math.pi - 1e-9 or point_in_convex(hull, p):
        return None
    return (lo, (float(hull[lo, 0]), float(hull[lo, 1]))), (hi, (float(hull[hi, 0]), float(hull[hi, 1])))


def point_in_convex(hull: np.ndarray, p: Point) -> bool:
    if len(hull) < 3:
        return False
    nxt = np.roll(hull, -1, axis=0)
    cr = (nxt[:, 0] - hull[:, 0]) * (p[1] - hull[:, 1]) - (nxt[:, 1] - hull[:, 1]) * (p[0] - hull[:, 0])
    return bool(np.all(cr > 0))


# -- first hit ------------------------------------------------------------------------
def _capsule_entry(ax: float, ay: float, dx: float, dy: float, pts: np.ndarray, r: float) -> float:
    """Smallest t in [0, 1] where a + t d comes within ``r`` of the closed polygon ``pts``'s
    boundary (the union of the capsules of radius r around its edges), inf when it never does.
    Vectorised over the edges (a polygon of 1000 points costs microseconds, where buffering it
    took seconds)."""
    A = pts
    B = np.roll(pts, -1, axis=0)
    best = np.full(len(A), np.inf)
    dd = dx * dx + dy * dy
    # the disks at the vertices
    fx, fy = ax - A[:, 0], ay - A[:, 1]
    bq = fx * dx + fy * dy
    c = fx * fx + fy * fy - r * r
    if dd > 0.0:
        disc = bq * bq - dd * c
        ok = disc >= 0.0
        sq = np.sqrt(np.where(ok, disc, 0.0))
        t0, t1 = (-bq - sq) / dd, (-bq + sq) / dd
        ok &= t1 >= 0.0
        best = np.where(ok, np.maximum(t0, 0.0), best)
    else:
        best = np.where(c < 0.0, 0.0, best)
    # the rectangles along the edges: |n.(P - A)| < r and 0 <= e.(P - A) <= |e|^2
    ex, ey = B[:, 0] - A[:, 0], B[:, 1] - A[:, 1]
    L = np.hypot(ex, ey)
    Ls = np.maximum(L, 1e-300)
    nx, ny = -ey / Ls, ex / Ls
    s0 = nx * fx + ny * fy
    s1 = nx * dx + ny * dy
    u0 = (ex * fx + ey * fy) / Ls
    u1 = (ex * dx + ey * dy) / Ls
    lo = np.zeros(len(A))
    hi = np.ones(len(A))
    with np.errstate(divide="ignore", invalid="ignore"):
        for q0, q1, a_, b_ in ((s0, s1, -r, r), (u0, u1, 0.0, L)):
            par = np.abs(q1) < 1e-15
            ta, tb = (a_ - q0) / np.where(par, 1.0, q1), (b_ - q0) / np.where(par, 1.0, q1)
            tmin, tmax = np.minimum(ta, tb), np.maximum(ta, tb)
            inside = (q0 > a_) & (q0 < b_)
            tmin = np.where(par, np.where(inside, -np.inf, np.inf), tmin)
            tmax = np.where(par, np.where(inside, np.inf, -np.inf), tmax)
            lo, hi = np.maximum(lo, tmin), np.minimum(hi, tmax)
    rect = np.where((lo < hi) & (L > 0.0), lo, np.inf)
    best = np.minimum(best, rect)
    t = float(best.min()) if len(best) else math.inf
    return t if t <= 1.0 else math.inf


def first_hit(world: Map, a: Point, b: Point, radius: float) -> int | None:
    """Index of the first obstacle (along a -> b) that the disk of ``radius`` sweeping the
    segment comes closer than 0 to, or None when the segment is free. A polygon's entry is
    computed on its edges (:func:`_capsule_entry`), never by buffering it."""
    if world.tree is None:
        return None
    line = LineString([a, b]) if a != b else ShapelyPoint(a)
    best_t, best_i = math.inf, None
    ax, ay = a
    dx, dy = b[0] - a[0], b[1] - a[1]
    L2 = dx * dx + dy * dy
    cand = np.asarray(world.candidates(line, radius), dtype=np.intp)
    if len(cand) == 0:
        return None
    # the obstacles the disk comes within 0 of (one vectorised distance call)
    near = cand[world.distances(cand, line) < radius]
    for i in near:
        i = int(i)
        ob = world.obstacles[i]
        if isinstance(ob, CircleObstacle):
            R = ob.radius + radius
            fx, fy = ax - ob.center[0], ay - ob.center[1]
            if L2 == 0.0:
                t = 0.0
            else:
                B = fx * dx + fy * dy
                C = fx * fx + fy * fy - R * R
                disc = max(B * B - L2 * C, 0.0)
                t = max((-B - math.sqrt(disc)) / L2, 0.0)
        else:
            t = _capsule_entry(ax, ay, dx, dy, np.asarray(ob.points, dtype=float), radius)
            if not math.isfinite(t):
                t = 0.0
        if t < best_t:
            best_t, best_i = t, i
    return best_i


def dist(p: Point, q: Point) -> float:
    return math.hypot(q[0] - p[0], q[1] - p[1])


def representative_point(ob) -> Point:
    """A point inside the obstacle (its centre for a circle)."""
    if isinstance(ob, CircleObstacle):
        return ob.center
    c = ShapelyPolygon(ob.points).representative_point()
    return (c.x, c.y)


__all__ = [
    "OrientedCircle",
    "oriented_tangent",
    "arc_between",
    "chain",
    "exit_point",
    "silhouette",
    "group_hull",
    "circle_step",
    "first_hit",
    "dist",
    "representative_point",
    "CircleObstacle",
    "PolygonObstacle",
]
