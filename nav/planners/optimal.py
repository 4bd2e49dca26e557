"""The exact planner: shortest collision-free path of a disk robot among circles and polygons.

Problem. The robot centre moves in the free space: the plane minus every obstacle grown by
``R = R_r + delta`` (robot radius plus safety margin), and, when the map has bounds, inside the
bounds shrunk by ``R``. A grown circle is a circle of radius ``r + R``. A grown polygon (any
orientation, convex or not) is bounded by its edges offset by ``R`` and by arcs of radius ``R``
around its *convex* vertices; a shortest path never touches a reflex vertex nor an offset edge
except along it. So a shortest path is a chain of straight tangent segments and arcs of
"candidate circles": every circle obstacle (radius ``r + R``) and a radius-``R`` circle at every
convex vertex of every polygon.

Method: a tangent visibility graph searched with A*, lazily.
- A node is a tangent point on a candidate circle reached with an orientation (counter-clockwise
  or clockwise around it). From it the path may follow the circle, in that orientation, inside
  the free part of the circle it lies on, up to any departure tangent point, then run straight
  along the common tangent to another circle (4 kinds, outer/inner, fixed by the two
  orientations) or to the goal.
- The free part of each circle (angular intervals outside every other grown obstacle and inside
  the shrunk bounds) is computed once per circle, when first needed, from the breakpoints where
  the circle crosses other grown boundaries, so an arc is checked by two interval look-ups.
- The tangents leaving a (circle, orientation) are computed for all circles at once with numpy
  and cached per map; tangent points outside a vertex's normal wedge (those entering the
  polygon) are pruned at once. A tangent segment is collision checked only when A* pops it (the
  successors of a node are kept as one sorted bundle in the heap), in vectorised batches
  (STRtree bounding-box filter, then exact segment-to-circle and segment-to-edge distances), and
  the verdict is cached for later queries on the same map.
- The heuristic is the Euclidean distance to the goal (consistent), so the first goal reached
  is the shortest path. The search is complete: when the open list runs dry no path exists in
  the free space and :class:`NoPath` (``unreachable``) is raised.

Per-map preprocessing is cached per Map object (maps are immutable), keyed also by the grown
radius, so repeated queries on one map are fast.

Margins.
- Start or goal inside the margin zone (their clearance to the true obstacles or the bounds is
  between 0 and delta): the planner uses, for the whole query, the largest margin <= delta for
  which both are free, i.e. ``min(delta, clearance(start), clearance(goal))``, so it still plans
  (the path then keeps that smaller margin everywhere).
- The validated polyline samples arcs with chords of at most 5 mm, which cut inside an arc of
  radius ``rho`` by up to ``rho - sqrt(rho^2 - 2.5^2)``. So the margin actually used is at
  least ``sqrt(R_r^2 + 2.5^2) - R_r + 1e-4`` (about 0.044 mm for the Khepera IV) so that the
  sampled polyline never touches a true obstacle even with delta = 0 (unless start or goal is
  closer than that to an obstacle, in which case the previous rule wins).

Collision checks use a tolerance of about 1e-9 of the map's coordinate scale, so tangency
counts as free; geometry is exact (the tolerance is far below the extra margin above). Units: mm.
"""

from __future__ import annotations

import heapq
import math
import weakref

import numpy as np
import shapely
from shapely.strtree import STRtree

from nav.errors import GoalInObstacle, NoPath, StartInCollision
from nav.planners.base import DangerCircle, Planner, RawPlan
from nav.segments import Arc, Line
from nav.world import CircleObstacle, Map

Point = tuple[float, float]
TWO_PI = 2.0 * math.pi
#: longest chord of the validated polyline (nav.planning samples every <= 5 mm)
_CHORD_MM = 5.0
#: rows collision-checked together when A* pops an unchecked tangent
_BATCH = 48


# --------------------------------------------------------------------------------------
# small vectorised geometry helpers
# --------------------------------------------------------------------------------------
def _tangents(x1, y1, r1s, x2, y2, r2s, slack):
    """Directed common tangents from circle 1 to circle 2 (arrays broadcast together).

    ``r1s = s1 * r1`` and ``r2s = s2 * r2`` are signed radii: ``s = +1`` when the path goes
    counter-clockwise around the circle (centre on its left), -1 clockwise; 0 for a point.
    Returns (ok, length, p1x, p1y, p2x, p2y, ux, uy)."""
    dx = x2 - x1
    dy = y2 - y1
    d2 = dx * dx + dy * dy
    k = r2s - r1s
    l2 = d2 - k * k
    ok = (d2 > 0.0) & (l2 > -slack)
    L = np.sqrt(np.maximum(l2, 0.0))
    inv = 1.0 / np.maximum(d2, 1e-300)
    ux = (L * dx + k * dy) * inv
    uy = (L * dy - k * dx) * inv
    # the tangent point on a circle is c - s r left(u), left(u) = (-uy, ux)
    p1x = x1 + r1s * uy
    p1y = y1 - r1s * ux
    p2x = x2 + r2s * uy
    p2y = y2 - r2s * ux
    return ok, L, p1x, p1y, p2x, p2y, ux, uy


def _pt_seg_dist2(px, py, ax, ay, bx, by):
    """Squared distance from points to segments (broadcast)."""
    ex = bx - ax
    ey = by - ay
    ee = np.maximum(ex * ex + ey * ey, 1e-300)
    t = ((px - ax) * ex + (py - ay) * ey) / ee
    t = np.minimum(np.maximum(t, 0.0), 1.0)
    qx = ax + t * ex - px
    qy = ay + t * ey - py
    return qx * qx + qy * qy


def _seg_seg_close(px0, py0, px1, py1, qx0, qy0, qx1, qy1, thr):
    """True where segment p and segment q come closer than ``thr`` (> 0) or cross."""
    rx, ry = px1 - px0, py1 - py0
    sx, sy = qx1 - qx0, qy1 - qy0
    d1 = sx * (py0 - qy0) - sy * (px0 - qx0)
    d2 = sx * (py1 - qy0) - sy * (px1 - qx0)
    d3 = rx * (qy0 - py0) - ry * (qx0 - px0)
    d4 = rx * (qy1 - py0) - ry * (qx1 - px0)
    crossing = (d1 * d2 < 0.0) & (d3 * d4 < 0.0)
    t2 = thr * thr
    m = _pt_seg_dist2(px0, py0, qx0, qy0, qx1, qy1)
    m = np.minimum(m, _pt_seg_dist2(px1, py1, qx0, qy0, qx1, qy1))
    m = np.minimum(m, _pt_seg_dist2(qx0, qy0, px0, py0, px1, py1))
    m = np.minimum(m, _pt_seg_dist2(qx1, qy1, px0, py0, px1, py1))
    return crossing | (m < t2)


def _in_range(ang, lo, width, eps):
    """Angles within the counter-clockwise range [lo, lo + width] (+- eps); width >= 2 pi: all."""
    t = np.mod(ang - lo, TWO_PI)
    return (width >= TWO_PI) | (t <= width + eps) | (t >= TWO_PI - eps)


# --------------------------------------------------------------------------------------
# per-map preprocessing
# --------------------------------------------------------------------------------------
class _Intervals:
    """Free angular intervals of one candidate circle: starts ``a`` and lengths ``ln`` (CCW)."""

    __slots__ = ("a", "ln", "full", "eps")

    def __init__(self, a: np.ndarray, ln: np.ndarray, full: bool, eps: float):
        self.a = a
        self.ln = ln
        self.full = full
        self.eps = eps

    def locate(self, ang: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Interval index (-1: in none) and position along it (rad from its start)."""
        ang = np.atleast_1d(np.asarray(ang, dtype=float))
        if self.full:
            return np.zeros(ang.shape, dtype=np.int64), np.mod(ang, TWO_PI)
        if len(self.a) == 0:
            return np.full(ang.shape, -1, dtype=np.int64), np.zeros(ang.shape)
        t = np.mod(ang[:, None] - self.a[None, :], TWO_PI)
        t = np.where(t >= TWO_PI - self.eps, t - TWO_PI, t)  # just before the start
        inside = t <= self.ln[None, :] + self.eps
        idx = np.where(inside.any(axis=1), np.argmax(inside, axis=1), -1)
        pos = t[np.arange(len(ang)), np.maximum(idx, 0)]
        return idx, pos


class _Table:
    """Tangents leaving one (circle, orientation) (or the start point) towards every circle."""

    __slots__ = ("uid", "j", "s2", "phi", "psi", "L", "p1x", "p1y", "p2x", "p2y", "iv", "pos", "status")

    def __init__(self, uid, j, s2, phi, psi, L, p1x, p1y, p2x, p2y, iv, pos):
        self.uid = uid
        self.j = j
        self.s2 = s2
        self.phi = phi
        self.psi = psi
        self.L = L
        self.p1x = p1x
        self.p1y = p1y
        self.p2x = p2x
        self.p2y = p2y
        self.iv = iv
        self.pos = pos
        self.status = np.zeros(len(j), dtype=np.int8)  # 0 unknown, 1 free, -1 blocked


class _Base:
    """The map's geometry as flat arrays, independent of the margin: circle obstacles, polygon
    edges (counter-clockwise, outward normals) and convex vertices with their normal wedges."""

    def __init__(self, world: Map):
        co = [ob for ob in world.obstacles if isinstance(ob, CircleObstacle)]
        self.cox = np.array([ob.center[0] for ob in co], dtype=float)
        self.coy = np.array([ob.center[1] for ob in co], dtype=float)
        self.cr = np.array([ob.radius for ob in co], dtype=float)
        self.n_co = len(co)
        polys = []
        for ob in world.obstacles:
            if isinstance(ob, CircleObstacle):
                continue
            p = np.asarray(ob.points, dtype=float)
            q = np.roll(p, -1, axis=0)
            if np.any((p == q).all(axis=1)):  # repeated consecutive points
                p = p[~(p == q).all(axis=1)]
                if len(p) < 3:
                    continue
                q = np.roll(p, -1, axis=0)
            if float(np.sum(p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1])) < 0.0:
                p = p[::-1].copy()
            polys.append(p)
        self.polys = polys
        sizes = np.array([len(p) for p in polys], dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]) if len(polys) else np.zeros(0, dtype=np.int64)
        self.poly_edges = [(int(a), int(a + n)) for a, n in zip(starts, sizes)]
        if polys:
            a = np.concatenate(polys)
            idx = np.arange(len(a))
            owner_start = np.repeat(starts, sizes)
            owner_size = np.repeat(sizes, sizes)
            nxt = owner_start + (idx - owner_start + 1) % owner_size
            prv = owner_start + (idx - owner_start - 1) % owner_size
            b = a[nxt]
        else:
            a = b = np.zeros((0, 2))
            nxt = prv = np.zeros(0, dtype=np.int64)
        e = b - a
        ln = np.hypot(e[:, 0], e[:, 1])
        self.eax, self.eay, self.ebx, self.eby = a[:, 0].copy(), a[:, 1].copy(), b[:, 0].copy(), b[:, 1].copy()
        self.enx = e[:, 1] / np.maximum(ln, 1e-300)
        self.eny = -e[:, 0] / np.maximum(ln, 1e-300)
        self.emx, self.emy, self.ehl = 0.5 * (a[:, 0] + b[:, 0]), 0.5 * (a[:, 1] + b[:, 1]), 0.5 * ln
        self.n_e = len(a)
        # vertex k = a[k] sits between edge prv[k] (incoming) and edge k (outgoing)
        ep, lp = e[prv], ln[prv]
        den = np.maximum(lp * ln, 1e-300)
        cr = (ep[:, 0] * e[:, 1] - ep[:, 1] * e[:, 0]) / den
        dt = (ep[:, 0] * e[:, 0] + ep[:, 1] * e[:, 1]) / den
        convex = cr > 1e-12
        self.vx, self.vy = a[convex, 0].copy(), a[convex, 1].copy()
        self.vlo = np.arctan2(self.eny[prv], self.enx[prv])[convex]
        self.vw = np.arctan2(cr, dt)[convex]
        scale = 1.0
        if self.n_co:
            scale = max(scale, float(np.max(np.abs(self.cox) + self.cr)), float(np.max(np.abs(self.coy) + self.cr)))
        if self.n_e:
            scale = max(scale, float(np.abs(a).max()))
        self.bounds = world.bounds
        if world.bounds is not None:
            bb = world.bounds
            scale = max(scale, abs(bb.xmin), abs(bb.xmax), abs(bb.ymin), abs(bb.ymax))
        self.scale = scale
        self.poly_tree = (
            STRtree(shapely.box(*np.array([np.r_[p.min(axis=0), p.max(axis=0)] for p in polys]).T))
            if polys else None
        )

    def inside_polygon(self, px: float, py: float, q: int) -> bool:
        s, t = self.poly_edges[q]
        ay, by = self.eay[s:t], self.eby[s:t]
        ax, bx = self.eax[s:t], self.ebx[s:t]
        straddle = (ay > py) != (by > py)
        if not straddle.any():
            return False
        ax, ay, bx, by = ax[straddle], ay[straddle], bx[straddle], by[straddle]
        xc = ax + (bx - ax) * (py - ay) / (by - ay)
        return bool(np.count_nonzero(px < xc) % 2)

    def clearance(self, p: Point, robot_radius: float) -> float:
        """Clearance (mm) of the robot disk at ``p``: to the true obstacles and the bounds."""
        px, py = p
        c = math.inf
        if self.n_co:
            c = float(np.min(np.hypot(self.cox - px, self.coy - py) - self.cr))
        if self.n_e:
            d = float(np.sqrt(np.min(_pt_seg_dist2(px, py, self.eax, self.eay, self.ebx, self.eby))))
            for q in self.poly_tree.query(shapely.points(px, py)):
                if self.inside_polygon(px, py, int(q)):
                    d = -d
                    break
            c = min(c, d)
        c -= robot_radius
        if self.bounds is not None:
            b = self.bounds
            c = min(c, px - b.xmin - robot_radius, b.xmax - px - robot_radius,
                    py - b.ymin - robot_radius, b.ymax - py - robot_radius)
        return c


class _Prep:
    """Everything about one map and one grown radius ``R`` that does not depend on the query."""

    def __init__(self, base: _Base, R: float):
        self.R = R
        self.base = base
        self.scale = scale = base.scale + R
        self.tol = 1e-9 * scale + 1e-9  # mm, collision tolerance (tangency is free)
        self.cox, self.coy = base.cox, base.coy
        self.cor = base.cr + R
        self.n_co = base.n_co
        self.eax, self.eay, self.ebx, self.eby = base.eax, base.eay, base.ebx, base.eby
        self.enx, self.eny = base.enx, base.eny
        self.n_e = base.n_e
        self.poly_edges = base.poly_edges
        self.poly_tree = base.poly_tree
        # bounding circles of every primitive (grown circle obstacles, then edge stadiums)
        self.bcx = np.concatenate([self.cox, base.emx])
        self.bcy = np.concatenate([self.coy, base.emy])
        self.bcr = np.concatenate([self.cor, base.ehl + R]) + 2 * self.tol

        # candidate circles: circle obstacles then convex vertices (duplicates merged)
        nv = len(base.vx)
        cx = np.concatenate([self.cox, base.vx])
        cy = np.concatenate([self.coy, base.vy])
        rho = np.concatenate([self.cor, np.full(nv, R)])
        lo = np.concatenate([np.zeros(self.n_co), base.vlo])
        width = np.concatenate([np.full(self.n_co, 4.0 * math.pi), base.vw])
        if len(cx):
            key = np.round(np.column_stack([cx, cy, rho]) / (10.0 * self.tol))
            _, first = np.unique(key, axis=0, return_index=True)
            if len(first) < len(cx):
                first = np.sort(first)
                cx, cy, rho, lo, width = cx[first], cy[first], rho[first], lo[first], width[first]
        self.cx, self.cy, self.rho, self.lo, self.width = cx, cy, rho, lo, width
        self.n = len(cx)
        self.eps_ang = 10.0 * self.tol / np.maximum(rho, 1e-12) + 1e-12

        # bounds shrunk by R
        self.bounds = None
        if base.bounds is not None:
            b = base.bounds
            self.bounds = (b.xmin + R, b.ymin + R, b.xmax - R, b.ymax - R)

        # spatial index over grown circle obstacles and edges (bounding boxes, inflated by tol)
        g = R + 2 * self.tol
        boxes = []
        if self.n_co:
            m = self.cor + 2 * self.tol
            boxes.append(shapely.box(self.cox - m, self.coy - m, self.cox + m, self.coy + m))
        if self.n_e:
            boxes.append(
                shapely.box(
                    np.minimum(self.eax, self.ebx) - g,
                    np.minimum(self.eay, self.eby) - g,
                    np.maximum(self.eax, self.ebx) + g,
                    np.maximum(self.eay, self.eby) + g,
                )
            )
        self.tree = STRtree(np.concatenate(boxes)) if boxes else None
        self.tables: dict[tuple[int, int], _Table] = {}
        self.intervals: dict[int, _Intervals] = {}
        self._uid = 0

    # -- collision checks ------------------------------------------------------------------
    def in_bounds(self, x, y):
        if self.bounds is None:
            return np.ones(np.shape(x), dtype=bool)
        t = self.tol
        x0, y0, x1, y1 = self.bounds
        return (x >= x0 - t) & (x <= x1 + t) & (y >= y0 - t) & (y <= y1 + t)

    def segments_free(self, x0, y0, x1, y1) -> np.ndarray:
        """Which segments stay out of every grown obstacle's interior (endpoints assumed free
        of polygon interiors and inside the bounds)."""
        x0 = np.asarray(x0, dtype=float); y0 = np.asarray(y0, dtype=float)
        x1 = np.asarray(x1, dtype=float); y1 = np.asarray(y1, dtype=float)
        K = len(x0)
        free = np.ones(K, dtype=bool)
        if self.tree is None or K == 0:
            return free
        coords = np.empty((K, 2, 2))
        coords[:, 0, 0] = x0; coords[:, 0, 1] = y0; coords[:, 1, 0] = x1; coords[:, 1, 1] = y1
        deg = (x0 == x1) & (y0 == y1)
        if deg.any():
            coords[deg, 1, 0] += self.tol  # a point: give GEOS a tiny segment
        si, ti = self.tree.query(shapely.linestrings(coords))
        if len(si) == 0:
            return free
        # bounding circles first: exact for circle obstacles, a filter for edges
        d2 = _pt_seg_dist2(self.bcx[ti], self.bcy[ti], x0[si], y0[si], x1[si], y1[si])
        is_c = ti < self.n_co
        r = self.bcr[ti] - np.where(is_c, 3 * self.tol, 0.0)
        near = d2 < r * r
        hit = near & is_c
        free[si[hit]] = False
        e = near & ~is_c
        if e.any():
            s, k = si[e], ti[e] - self.n_co
            close = _seg_seg_close(
                x0[s], y0[s], x1[s], y1[s], self.eax[k], self.eay[k], self.ebx[k], self.eby[k], self.R - self.tol
            )
            free[s[close]] = False
        return free

    def points_forbidden(self, px, py, co_idx, e_idx, p_idx) -> np.ndarray:
        """Which points lie strictly inside a grown obstacle (among the given candidates) or
        outside the shrunk bounds."""
        tol = self.tol
        bad = ~self.in_bounds(px, py)
        if len(co_idx):
            d2 = (px[:, None] - self.cox[co_idx]) ** 2 + (py[:, None] - self.coy[co_idx]) ** 2
            r = self.cor[co_idx] - tol
            bad |= (d2 < r * r).any(axis=1)
        if len(e_idx):
            d2 = _pt_seg_dist2(
                px[:, None], py[:, None], self.eax[e_idx], self.eay[e_idx], self.ebx[e_idx], self.eby[e_idx]
            )
            bad |= (d2 < (self.R - tol) ** 2).any(axis=1)
        for q in p_idx:
            s, t = self.poly_edges[int(q)]
            ax, ay, bx, by = self.eax[s:t], self.eay[s:t], self.ebx[s:t], self.eby[s:t]
            X, Y = px[:, None], py[:, None]
            straddle = (ay > Y) != (by > Y)
            with np.errstate(divide="ignore", invalid="ignore"):
                xc = ax + (bx - ax) * (Y - ay) / np.where(by != ay, by - ay, 1.0)
            inside = (np.count_nonzero(straddle & (X < xc), axis=1) % 2) == 1
            bad |= inside
        return bad

    # -- free arcs of one circle ---------------------------------------------------------
    def get_intervals(self, i: int) -> _Intervals:
        iv = self.intervals.get(i)
        if iv is not None:
            return iv
        cx, cy, rho = float(self.cx[i]), float(self.cy[i]), float(self.rho[i])
        eps = float(self.eps_ang[i])
        co_idx = np.zeros(0, dtype=np.int64)
        e_idx = np.zeros(0, dtype=np.int64)
        p_idx = np.zeros(0, dtype=np.int64)
        m = rho + 2 * self.tol
        box = shapely.box(cx - m, cy - m, cx + m, cy + m)
        if self.tree is not None:
            cand = self.tree.query(box)
            co_idx = cand[cand < self.n_co]
            e_idx = cand[cand >= self.n_co] - self.n_co
        if self.poly_tree is not None:
            p_idx = self.poly_tree.query(box)
        angs = [np.zeros(0)]
        # crossings with other circles: grown circle obstacles and radius-R disks at vertices
        ox = np.concatenate([self.cox[co_idx], self.eax[e_idx], self.ebx[e_idx]])
        oy = np.concatenate([self.coy[co_idx], self.eay[e_idx], self.eby[e_idx]])
        orr = np.concatenate([self.cor[co_idx], np.full(2 * len(e_idx), self.R)])
        if len(ox):
            dx, dy = ox - cx, oy - cy
            d = np.hypot(dx, dy)
            okd = d > 1e-12
            with np.errstate(divide="ignore", invalid="ignore"):
                cosv = (d * d + rho * rho - orr * orr) / (2.0 * d * rho)
            okc = okd & (np.abs(cosv) < 1.0)
            base = np.arctan2(dy[okc], dx[okc])
            half = np.arccos(cosv[okc])
            angs += [base + half, base - half]
            # a vertex sitting at this circle's centre: its edges' offset lines touch the circle
            # at their normals, where the free part starts or ends
            same = (~okd) & (np.abs(orr - rho) <= 10 * self.tol)
            if same.any():
                n_co_c = len(co_idx)
                ne = len(e_idx)
                which = np.nonzero(same)[0]
                which = which[which >= n_co_c]
                ek = e_idx[(which - n_co_c) % ne] if ne else np.zeros(0, dtype=np.int64)
                if len(ek):
                    base_n = np.arctan2(self.eny[ek], self.enx[ek])
                    angs += [base_n, base_n + math.pi]
        # crossings with the offset lines of edges (both sides)
        if len(e_idx):
            for sgn in (1.0, -1.0):
                axx = self.eax[e_idx] + sgn * self.R * self.enx[e_idx]
                ayy = self.eay[e_idx] + sgn * self.R * self.eny[e_idx]
                bxx = self.ebx[e_idx] + sgn * self.R * self.enx[e_idx]
                byy = self.eby[e_idx] + sgn * self.R * self.eny[e_idx]
                ex, ey = bxx - axx, byy - ayy
                fx, fy = axx - cx, ayy - cy
                A = ex * ex + ey * ey
                B = 2.0 * (fx * ex + fy * ey)
                C = fx * fx + fy * fy - rho * rho
                disc = B * B - 4 * A * C
                ok = (A > 0) & (disc >= 0)
                sq = np.sqrt(np.where(ok, disc, 0.0))
                for sg in (-1.0, 1.0):
                    t = (-B + sg * sq) / np.where(A > 0, 2 * A, 1.0)
                    okt = ok & (t >= -1e-9) & (t <= 1 + 1e-9)
                    angs.append(np.arctan2(ayy[okt] + t[okt] * ey[okt] - cy, axx[okt] + t[okt] * ex[okt] - cx))
        # crossings with the shrunk bounds
        if self.bounds is not None:
            x0, y0, x1, y1 = self.bounds
            for X in (x0, x1):
                v = (X - cx) / rho
                if abs(v) < 1.0:
                    a = math.acos(v)
                    angs.append(np.array([a, -a]))
            for Y in (y0, y1):
                v = (Y - cy) / rho
                if abs(v) < 1.0:
                    a = math.asin(v)
                    angs.append(np.array([a, math.pi - a]))
        # a vertex circle's own normal wedge
        if self.width[i] < TWO_PI:
            angs.append(np.array([self.lo[i], self.lo[i] + self.width[i]]))
        br = np.unique(np.mod(np.concatenate(angs), TWO_PI))
        if len(br) == 0:
            mids = np.array([0.0])
        else:
            nxt = np.append(br[1:], br[0] + TWO_PI)
            mids = 0.5 * (br + nxt)
        bad = self.points_forbidden(cx + rho * np.cos(mids), cy + rho * np.sin(mids), co_idx, e_idx, p_idx)
        if len(br) == 0 or not bad.any():
            res = _Intervals(np.zeros(1), np.array([TWO_PI]), not bad.any(), eps)
            if bad.any():
                res = _Intervals(np.zeros(0), np.zeros(0), False, eps)
        else:
            # rotate so that the first sub-interval follows a blocked one, then merge free runs
            nb = len(br)
            k0 = int(np.argmax(bad))  # a blocked sub-interval
            starts, lens = [], []
            cur_a, cur_l = None, 0.0
            for step in range(1, nb + 1):
                k = (k0 + step) % nb
                a = br[k]
                ln = (br[(k + 1) % nb] - a) % TWO_PI if nb > 1 else TWO_PI
                if not bad[k]:
                    if cur_a is None:
                        cur_a, cur_l = a, ln
                    else:
                        cur_l += ln
                elif cur_a is not None:
                    starts.append(cur_a); lens.append(cur_l)
                    cur_a = None
            if cur_a is not None:
                starts.append(cur_a); lens.append(cur_l)
            res = _Intervals(np.array(starts), np.array(lens), False, eps)
        self.intervals[i] = res
        return res

    # -- tangents leaving a circle -------------------------------------------------------
    def new_uid(self) -> int:
        self._uid += 1
        return self._uid

    def get_table(self, i: int, s: int) -> _Table:
        key = (i, s)
        tb = self.tables.get(key)
        if tb is not None:
            return tb
        n = self.n
        j = np.concatenate([np.arange(n), np.arange(n)])
        s2 = np.concatenate([np.ones(n, dtype=np.int64), -np.ones(n, dtype=np.int64)])
        keep = j != i
        j, s2 = j[keep], s2[keep]
        ri = float(self.rho[i])
        ok, L, p1x, p1y, p2x, p2y, ux, uy = _tangents(
            self.cx[i], self.cy[i], s * ri, self.cx[j], self.cy[j], s2 * self.rho[j], 1e-9 * self.scale
        )
        phi = np.arctan2(-s * ux, s * uy)
        psi = np.arctan2(-s2 * ux, s2 * uy)
        ok &= _in_range(psi, self.lo[j], self.width[j], self.eps_ang[j])
        ok &= _in_range(phi, self.lo[i], self.width[i], self.eps_ang[i])
        ok &= self.in_bounds(p1x, p1y) & self.in_bounds(p2x, p2y)
        ivs = self.get_intervals(i)
        sel = np.nonzero(ok)[0]
        iv, pos = ivs.locate(phi[sel])
        good = iv >= 0
        sel, iv, pos = sel[good], iv[good], pos[good]
        tb = _Table(
            self.new_uid(), j[sel], s2[sel], phi[sel], psi[sel], L[sel],
            p1x[sel], p1y[sel], p2x[sel], p2y[sel], iv, pos,
        )
        self.tables[key] = tb
        return tb


# one preprocessing per Map object (maps are immutable): the base geometry and, per grown
# radius, the search structures
_CACHE: dict[int, tuple[weakref.ref, _Base, dict[float, _Prep]]] = {}


def _get_base(world: Map) -> tuple[_Base, dict[float, _Prep]]:
    wid = id(world)
    entry = _CACHE.get(wid)
    if entry is None or entry[0]() is not world:
        entry = (weakref.ref(world, lambda _r, wid=wid: _CACHE.pop(wid, None)), _Base(world), {})
        _CACHE[wid] = entry
    return entry[1], entry[2]


def _get_prep(world: Map, R: float) -> _Prep:
    base, preps = _get_base(world)
    prep = preps.get(R)
    if prep is None:
        if len(preps) >= 8:  # many distinct margins on one map: keep the cache bounded
            preps.pop(next(iter(preps)))
        prep = _Prep(base, R)
        preps[R] = prep
    return prep


# --------------------------------------------------------------------------------------
# the planner
# --------------------------------------------------------------------------------------
class OptimalPlanner(Planner):
    """Exact shortest path for the disk robot with safety margin (see the module docstring).

    The margin used is ``min(delta, clearance(start), clearance(goal))`` when start or goal
    lies within delta of an obstacle or the bounds (but not in collision), and at least the
    ~0.044 mm that keeps the 5 mm polyline's chords off the obstacles; otherwise delta.
    """

    name = "optimal"

    def effective_margin(self, start: Point, goal: Point) -> float:
        R_r = self.robot.radius_mm
        m_min = math.sqrt(R_r * R_r + (_CHORD_MM / 2) ** 2) - R_r + 1e-4
        m = max(self.margin_mm, m_min)
        base, _ = _get_base(self.world)
        cs = base.clearance(start, R_r)
        if cs < 0:
            raise StartInCollision(f"start ({start[0]:g}, {start[1]:g}) is in collision")
        cg = base.clearance(goal, R_r)
        if cg < 0:
            raise GoalInObstacle(f"goal ({goal[0]:g}, {goal[1]:g}) is in collision")
        lim = min(cs, cg)
        if lim < m:
            m = max(0.0, lim - 1e-7 * (1.0 + lim))
        return m

    def compute(self, start: Point, goal: Point) -> RawPlan:
        start = (float(start[0]), float(start[1]))
        goal = (float(goal[0]), float(goal[1]))
        margin = self.effective_margin(start, goal)
        R = self.robot.radius_mm + margin
        notes = {"margin_mm": margin}
        if start == goal:
            return RawPlan(segments=(), notes=notes)
        prep = _get_prep(self.world, R)
        sx, sy = start
        gx, gy = goal
        if prep.segments_free(np.array([sx]), np.array([sy]), np.array([gx]), np.array([gy]))[0]:
            return RawPlan(segments=(Line(start, goal),), notes=notes)
        return _search(prep, start, goal, notes)


def _search(prep: _Prep, start: Point, goal: Point, notes: dict) -> RawPlan:
    sx, sy = start
    gx, gy = goal
    n = prep.n
    if n == 0:
        raise NoPath("no way around the obstacles", reason="unreachable")
    slack = 1e-9 * prep.scale
    cx, cy, rho = prep.cx, prep.cy, prep.rho

    # tangents from every (circle, orientation) to the goal, for this query
    # index: 2 * i + (0 for s = +1, 1 for s = -1)
    ci = np.repeat(np.arange(n), 2)
    cs = np.tile(np.array([1, -1]), n)
    ok, gL, gp1x, gp1y, _, _, gux, guy = _tangents(cx[ci], cy[ci], cs * rho[ci], gx, gy, 0.0, slack)
    gphi = np.arctan2(-cs * gux, cs * guy)
    ok &= _in_range(gphi, prep.lo[ci], prep.width[ci], prep.eps_ang[ci]) & prep.in_bounds(gp1x, gp1y)
    g_ok = ok
    g_status = np.zeros(2 * n, dtype=np.int8)

    # tangents from the start to every circle
    j = np.concatenate([np.arange(n), np.arange(n)])
    s2 = np.concatenate([np.ones(n, dtype=np.int64), -np.ones(n, dtype=np.int64)])
    ok, L, _, _, p2x, p2y, ux, uy = _tangents(sx, sy, 0.0, cx[j], cy[j], s2 * rho[j], slack)
    psi = np.arctan2(-s2 * ux, s2 * uy)
    ok &= _in_range(psi, prep.lo[j], prep.width[j], prep.eps_ang[j]) & prep.in_bounds(p2x, p2y)
    sel = np.nonzero(ok)[0]
    z = np.zeros(len(sel))
    st = _Table(0, j[sel], s2[sel], z, psi[sel], L[sel], z + sx, z + sy, p2x[sel], p2y[sel],
                np.zeros(len(sel), dtype=np.int64), z)

    heap: list = []
    counter = 0
    # bundle: [table, order, f, arc_sweep, ptr, src_key, g, src_circle, src_s, theta]
    bundles: list[list] = []
    goal_entries: list[tuple] = []
    closed: dict = {}

    def push_bundle(tb: _Table, rows: np.ndarray, g_rows: np.ndarray, sweep: np.ndarray, src_key, src_i, src_s):
        nonlocal counter
        if len(rows) == 0:
            return
        f = g_rows + np.hypot(tb.p2x[rows] - gx, tb.p2y[rows] - gy)
        order = np.argsort(f, kind="stable")
        b = [tb, rows[order], f[order], g_rows[order], sweep[order], 0, src_key, src_i, src_s]
        bundles.append(b)
        counter += 1
        heapq.heappush(heap, (float(b[2][0]), counter, len(bundles) - 1))

    def expand(i: int, s: int, theta: float, g: float, key) -> None:
        nonlocal counter
        ivs = prep.get_intervals(i)
        iv, pos = ivs.locate(np.array([theta]))
        if iv[0] < 0:
            return
        iv0, t0 = int(iv[0]), float(pos[0])
        r = float(rho[i])
        tb = prep.get_table(i, s)
        if len(tb.j):
            if ivs.full:
                ang = np.mod(s * (tb.phi - theta), TWO_PI)
                ang = np.where(ang > TWO_PI - prep.eps_ang[i], 0.0, ang)
                rows = np.arange(len(tb.j))
            else:
                rows = np.nonzero(tb.iv == iv0)[0]
                ang = (tb.pos[rows] - t0) * s
                keep = ang >= -ivs.eps
                rows, ang = rows[keep], np.maximum(ang[keep], 0.0)
            if len(rows):
                push_bundle(tb, rows, g + r * ang + tb.L[rows], s * ang, key, i, s)
        # towards the goal
        gi = 2 * i + (0 if s > 0 else 1)
        if g_ok[gi]:
            phi = float(gphi[gi])
            if ivs.full:
                ang = (s * (phi - theta)) % TWO_PI
                if ang > TWO_PI - prep.eps_ang[i]:
                    ang = 0.0
            else:
                giv, gpos = ivs.locate(np.array([phi]))
                if int(giv[0]) != iv0:
                    return
                ang = (float(gpos[0]) - t0) * s
                if ang < -ivs.eps:
                    return
                ang = max(ang, 0.0)
            gg = g + r * ang + float(gL[gi])
            goal_entries.append((key, i, s, s * ang, gi))
            counter += 1
            heapq.heappush(heap, (gg, counter, -len(goal_entries)))

    push_bundle(st, np.arange(len(st.j)), st.L.copy(), np.zeros(len(st.j)), None, -1, 0)

    while heap:
        f, _, bid = heapq.heappop(heap)
        if bid < 0:
            key, i, s, sweep, gi = goal_entries[-bid - 1]
            if g_status[gi] == 0:
                free = prep.segments_free(gp1x[gi:gi + 1], gp1y[gi:gi + 1], np.array([gx]), np.array([gy]))[0]
                g_status[gi] = 1 if free else -1
            if g_status[gi] < 0:
                continue
            return _build(prep, start, goal, closed, key, (i, s, sweep), notes)
        b = bundles[bid]
        tb, order, fs, gs, sw, ptr = b[0], b[1], b[2], b[3], b[4], b[5]
        r_row = int(order[ptr])
        b[5] = ptr + 1
        if ptr + 1 < len(order):
            counter += 1
            heapq.heappush(heap, (float(fs[ptr + 1]), counter, bid))
        key = (tb.uid, r_row)
        if key in closed:
            continue
        stt = tb.status[r_row]
        if stt == 0:
            cand = order[ptr:ptr + _BATCH]
            cand = cand[tb.status[cand] == 0]
            free = prep.segments_free(tb.p1x[cand], tb.p1y[cand], tb.p2x[cand], tb.p2y[cand])
            tb.status[cand] = np.where(free, 1, -1)
            stt = tb.status[r_row]
        if stt < 0:
            continue
        closed[key] = (b[6], b[7], b[8], float(sw[ptr]), tb, r_row)
        expand(int(tb.j[r_row]), int(tb.s2[r_row]), float(tb.psi[r_row]), float(gs[ptr]), key)
    raise NoPath("the goal cannot be reached in the free space", reason="unreachable")


def _build(prep: _Prep, start: Point, goal: Point, closed: dict, key, last, notes: dict) -> RawPlan:
    """Turn the chain of settled tangents into Line/Arc pieces joined end to end."""
    # arcs in order: each (circle i, start angle, sweep)
    arcs = []
    i, s, sweep = last[0], last[1], last[2]
    while key is not None:
        src_key, src_i, src_s, src_sweep, tb, r_row = closed[key]
        # arriving at circle tb.j[r_row] at angle psi; leaving it with ``sweep``
        arcs.append((int(tb.j[r_row]), float(tb.psi[r_row]), sweep))
        key, sweep = src_key, src_sweep
    arcs.reverse()
    segs: list = []
    cur = start
    turning, danger = [], []
    for ci, a0, sw in arcs:
        c = (float(prep.cx[ci]), float(prep.cy[ci]))
        r = float(prep.rho[ci])
        arc = Arc(c, r, a0, sw)
        p = arc.start_point
        if math.hypot(p[0] - cur[0], p[1] - cur[1]) > 1e-9:
            segs.append(Line(cur, p))
            cur = p
        if abs(sw) * r > 1e-9:
            segs.append(arc)
            cur = arc.end_point
        turning.append(c)
        danger.append(DangerCircle(c, r))
    if math.hypot(goal[0] - cur[0], goal[1] - cur[1]) > 1e-9 or not segs:
        segs.append(Line(cur, goal))
    elif isinstance(segs[-1], Line):
        segs[-1] = Line(segs[-1].start, goal)
    return RawPlan(
        segments=tuple(segs), turning_points=tuple(turning), danger_circles=tuple(danger), free_segments=(), notes=notes
    )
