"""The world model: maps of circle and polygon obstacles with optional bounds.

The Map document is docs/contract.md's ("Map document"). :func:`Map.from_dict` validates it and
raises :class:`MapError` with a message that names the offending obstacle. Unknown fields are refused (:class:`UnknownField`, naming the nearest valid name), never dropped.
Geometry is held both
as plain numbers (for the planners' analytic tangents) and as shapely 2 geometries indexed by an
STRtree (for distance and intersection queries on large maps). Units: mm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Iterable, Sequence

import numpy as np
import shapely
from shapely.geometry import LineString, Point as ShapelyPoint, Polygon as ShapelyPolygon
from shapely.strtree import STRtree

Point = tuple[float, float]


class MapError(ValueError):
    """An unusable Map document; the message names the field or obstacle."""


class UnknownField(MapError):
    """A field the document does not define (a typo such as ``"obstacle"`` or ``"centre"``):
    refused, never dropped. ``field`` is the unknown name, ``where`` the object holding it,
    ``suggestion`` the nearest valid name (or None)."""

    def __init__(self, field: str, where: str, valid: Sequence[str]) -> None:
        self.field = field
        self.where = where
        self.valid = tuple(valid)
        self.suggestion = nearest_name(field, valid)
        super().__init__(unknown_field_message(field, where, valid))


def nearest_name(name: Any, valid: Sequence[str]) -> str | None:
    """The valid name closest to ``name`` (difflib), or None when none is close."""
    import difflib

    found = difflib.get_close_matches(str(name), list(valid), n=1, cutoff=0.6)
    if not found:  # a different case or a prefix ("Obstacles", "obs") still suggests
        low = str(name).lower()
        found = [v for v in valid if v.lower() == low or (len(low) >= 3 and v.startswith(low))][:1]
    return found[0] if found else None


def unknown_field_message(field: Any, where: str, valid: Sequence[str]) -> str:
    """``unknown field 'centre' in obstacle '0' (did you mean 'center'?)``; without a close
    name, the valid ones are listed."""
    hint = nearest_name(field, valid)
    tail = f"did you mean {hint!r}?" if hint else "valid fields: " + ", ".join(valid)
    return f"unknown field {str(field)!r} in {where} ({tail})"


def check_fields(doc: dict, valid: Sequence[str], where: str) -> None:
    """Raise :class:`UnknownField` for the first key of ``doc`` not in ``valid``."""
    for key in doc:
        if key not in valid:
            raise UnknownField(key, where, valid)


#: the fields each object of a Map document may carry (docs/contract.md, "Map document")
MAP_FIELDS = ("name", "bounds", "obstacles")
BOUNDS_FIELDS = ("xmin", "ymin", "xmax", "ymax")
#: the fields the service's ``GET /maps/{id}`` adds to a Map document: accepted back (and
#: ignored) wherever a caller passes ``also_allowed=STORED_MAP_FIELDS``, so a stored map is
#: usable as is (``POST /maps``, inline maps, the CLI's map files)
STORED_MAP_FIELDS = ("id", "created_at", "obstacle_count")
CIRCLE_FIELDS = ("id", "kind", "center", "radius")
POLYGON_FIELDS = ("id", "kind", "points")


@dataclass(frozen=True, slots=True)
class MapLimits:
    """Size limits for maps accepted from users (documented in README / docs/limits)."""

    max_obstacles: int = 5000
    max_points_per_polygon: int = 1000
    max_total_points: int = 100_000
    max_abs_coordinate_mm: float = 1e7


@dataclass(frozen=True, slots=True)
class Bounds:
    xmin: float
    ymin: float
    xmax: float
    ymax: float

    def contains_disk(self, p: Point, radius: float) -> bool:
        return (
            self.xmin + radius <= p[0] <= self.xmax - radius and self.ymin + radius <= p[1] <= self.ymax - radius
        )

    def to_dict(self) -> dict:
        return {"xmin": self.xmin, "ymin": self.ymin, "xmax": self.xmax, "ymax": self.ymax}


@dataclass(frozen=True, slots=True)
class CircleObstacle:
    id: str
    center: Point
    radius: float

    kind = "circle"

    def to_dict(self) -> dict:
        return {"id": self.id, "kind": "circle", "center": [self.center[0], self.center[1]], "radius": self.radius}


@dataclass(frozen=True, slots=True)
class PolygonObstacle:
    """A simple polygon (non-convex allowed), points as given (any orientation)."""

    id: str
    points: tuple[Point, ...]

    kind = "polygon"

    def to_dict(self) -> dict:
        return {"id": self.id, "kind": "polygon", "points": [[p[0], p[1]] for p in self.points]}


Obstacle = CircleObstacle | PolygonObstacle


def parse_number(value: Any, where: str, limits: MapLimits, error: type[MapError] = MapError) -> float:
    """``value`` as a finite float within the coordinate limit, else ``error`` naming ``where``
    (the World document of sim_robot passes its own subclass)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise error(f"{where}: expected a number, got {type(value).__name__} {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise error(f"{where}: must be finite, got {value!r}")
    if abs(v) > limits.max_abs_coordinate_mm:
        raise error(f"{where}: {v} is beyond the limit of +-{limits.max_abs_coordinate_mm:g} mm")
    return v


_num = parse_number


def _point(value: Any, where: str, limits: MapLimits) -> Point:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise MapError(f"{where}: expected a point [x, y], got {value!r}")
    return (_num(value[0], f"{where}[0]", limits), _num(value[1], f"{where}[1]", limits))


@dataclass(frozen=True)
class Map:
    """A validated map. Build with :meth:`from_dict` or :meth:`build`."""

    name: str
    obstacles: tuple[Obstacle, ...]
    bounds: Bounds | None = None
    # derived, filled by __post_init__
    geoms: tuple = field(default=(), compare=False, repr=False)
    tree: Any = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        geoms = []
        for ob in self.obstacles:
            if isinstance(ob, CircleObstacle):
                # Kept as the centre point: distance(g, circle) = distance(g, centre) - radius.
                geoms.append(ShapelyPoint(ob.center))
            else:
                geoms.append(ShapelyPolygon(ob.points))
        object.__setattr__(self, "geoms", tuple(geoms))
        object.__setattr__(self, "tree", STRtree(geoms) if geoms else None)
        radii = np.array([ob.radius if isinstance(ob, CircleObstacle) else 0.0 for ob in self.obstacles])
        object.__setattr__(self, "_radii", radii)
        # the geometries as an array, for one vectorised distance call over many obstacles
        garr = np.empty(len(geoms), dtype=object)
        garr[:] = geoms
        object.__setattr__(self, "_geom_arr", garr)
        # per-map memo for planners' preprocessing (hulls, blocks, tangent graphs); the map is
        # immutable, so entries never go stale
        object.__setattr__(self, "cache", {})

    # -- construction -------------------------------------------------------------------
    @classmethod
    def build(cls, obstacles: Iterable[Obstacle], bounds: Bounds | None = None, name: str = "map") -> "Map":
        return cls(name=name, obstacles=tuple(obstacles), bounds=bounds)

    @classmethod
    def from_dict(cls, doc: Any, limits: MapLimits = MapLimits(), also_allowed: Sequence[str] = ()) -> "Map":
        """Validate a Map document; raise :class:`MapError` naming what is wrong.

        Unknown fields (at the top level, in ``bounds``, in an obstacle) raise
        :class:`UnknownField` naming the nearest valid one; ``also_allowed``: further top-level
        fields the caller accepts and ignores (e.g. a stored map's ``id`` and ``created_at``)."""
        if not isinstance(doc, dict):
            raise MapError(f"map: expected a JSON object, got {type(doc).__name__}")
        if isinstance(doc.get("scenarios"), list) and "obstacles" not in doc:
            names = ", ".join(str(s.get("name")) for s in doc["scenarios"] if isinstance(s, dict))
            raise MapError(f"map: this is a collection of scenarios ({names}), not a Map document: "
                           "pick one with --scenario NAME")
        check_fields(doc, (*MAP_FIELDS, *also_allowed), "map")
        name = doc.get("name", "map")
        if not isinstance(name, str):
            raise MapError("map.name: expected a string")
        bounds = None
        if doc.get("bounds") is not None:
            b = doc["bounds"]
            if not isinstance(b, dict):
                raise MapError("map.bounds: expected an object {xmin, ymin, xmax, ymax}")
            check_fields(b, BOUNDS_FIELDS, "map.bounds")
            try:
                vals = {k: _num(b[k], f"map.bounds.{k}", limits) for k in ("xmin", "ymin", "xmax", "ymax")}
            except KeyError as e:
                raise MapError(f"map.bounds: missing {e.args[0]}") from None
            if not (vals["xmin"] < vals["xmax"] and vals["ymin"] < vals["ymax"]):
                raise MapError("map.bounds: need xmin < xmax and ymin < ymax")
            bounds = Bounds(**vals)
        raw = doc.get("obstacles", [])
        if not isinstance(raw, list):
            raise MapError("map.obstacles: expected a list")
        if len(raw) > limits.max_obstacles:
            raise MapError(f"map.obstacles: {len(raw)} obstacles, the limit is {limits.max_obstacles}")
        obstacles: list[Obstacle] = []
        seen: set[str] = set()
        total_points = 0
        for i, o in enumerate(raw):
            if not isinstance(o, dict):
                raise MapError(f"obstacle #{i}: expected an object")
            oid = o.get("id", str(i))
            if not isinstance(oid, (str, int)) or isinstance(oid, bool):
                raise MapError(f"obstacle #{i}: id must be a string")
            oid = str(oid)
            where = f"obstacle {oid!r}"
            if oid in seen:
                raise MapError(f"{where}: duplicate id")
            seen.add(oid)
            kind = o.get("kind")
            fields = {"circle": CIRCLE_FIELDS, "polygon": POLYGON_FIELDS}.get(kind, ("id", "kind", "center", "radius", "points"))
            check_fields(o, fields, f"obstacle {i}" if "id" not in o else f"obstacle {i} ({oid!r})")
            if kind == "circle":
                if "center" not in o or "radius" not in o:
                    raise MapError(f"{where}: a circle needs 'center' and 'radius'")
                c = _point(o["center"], f"{where}.center", limits)
                r = _num(o["radius"], f"{where}.radius", limits)
                if r <= 0:
                    raise MapError(f"{where}.radius: must be > 0, got {r:g}")
                obstacles.append(CircleObstacle(oid, c, r))
            elif kind == "polygon":
                pts_raw = o.get("points")
                if not isinstance(pts_raw, list):
                    raise MapError(f"{where}: a polygon needs 'points', a list of [x, y]")
                if len(pts_raw) > limits.max_points_per_polygon:
                    raise MapError(
                        f"{where}: {len(pts_raw)} points, the limit is {limits.max_points_per_polygon}"
                    )
                pts = [_point(p, f"{where}.points[{j}]", limits) for j, p in enumerate(pts_raw)]
                if len(pts) >= 2 and pts[0] == pts[-1]:
                    pts = pts[:-1]  # closed ring given: drop the repeated point
                if len(pts) < 3:
                    raise MapError(f"{where}: a polygon needs at least 3 distinct points, got {len(pts)}")
                poly = ShapelyPolygon(pts)
                if not poly.is_valid or poly.area <= 0:
                    reason = shapely.is_valid_reason(poly)
                    raise MapError(f"{where}: not a simple polygon ({reason})")
                total_points += len(pts)
                obstacles.append(PolygonObstacle(oid, tuple(pts)))
            else:
                raise MapError(f"{where}: unknown kind {kind!r} (expected 'circle' or 'polygon')")
        if total_points > limits.max_total_points:
            raise MapError(f"map: {total_points} polygon points, the limit is {limits.max_total_points}")
        return cls(name=name, obstacles=tuple(obstacles), bounds=bounds)

    def to_dict(self) -> dict:
        d: dict = {"name": self.name, "obstacles": [o.to_dict() for o in self.obstacles]}
        if self.bounds is not None:
            d["bounds"] = self.bounds.to_dict()
        return d

    # -- queries ------------------------------------------------------------------------
    def obstacle_distance(self, index: int, geom) -> float:
        """Distance (mm) from a shapely geometry to obstacle ``index`` (<= 0 inside/touching)."""
        d = shapely.distance(self.geoms[index], geom)
        r = self._radii[index]
        if r > 0.0:
            return float(d - r)
        if d == 0.0 and isinstance(geom, ShapelyPoint):
            # inside a polygon: negative depth, distance to its boundary
            return -float(shapely.distance(self.geoms[index].exterior, geom))
        return float(d)

    def candidates(self, geom, reach: float) -> np.ndarray:
        """Indices of obstacles that may lie within ``reach`` mm of ``geom`` (STRtree query)."""
        if self.tree is None:
            return np.zeros(0, dtype=int)
        if not self.obstacles:
            return np.zeros(0, dtype=int)
        max_r = float(self._radii.max()) if len(self._radii) else 0.0
        return self.tree.query(geom, predicate="dwithin", distance=reach + max_r)

    def clearance(self, geom, robot_radius: float, reach: float = 1e9) -> tuple[float, str | None]:
        """Smallest (distance - robot_radius) from ``geom`` (robot centre locus) to any obstacle,
        and the id of that obstacle. ``reach`` bounds the search (mm beyond the radius); when no
        obstacle lies within it, returns (inf, None)."""
        if not self.obstacles:
            return math.inf, None
        idx = (np.asarray(self.candidates(geom, robot_radius + reach), dtype=np.intp) if reach < 1e9
               else np.arange(len(self.obstacles)))
        if len(idx) == 0:
            return math.inf, None
        # one vectorised call: the same figures as obstacle_distance, obstacle by obstacle
        d = self.distances(idx, geom) - robot_radius
        k = int(np.argmin(d))  # the first of equal minima, as a loop keeping the strict minimum
        return float(d[k]), self.obstacles[int(idx[k])].id

    def distances(self, idx: np.ndarray, geom) -> np.ndarray:
        """:meth:`obstacle_distance` from ``geom`` to each obstacle of ``idx`` (an index array),
        in one vectorised call (mm)."""
        r = self._radii[idx]
        d = shapely.distance(self._geom_arr[idx], geom) - r
        if isinstance(geom, ShapelyPoint):
            for k in np.flatnonzero((d == 0.0) & (r == 0.0)):
                # inside a polygon: negative depth, distance to its boundary
                d[k] = -float(shapely.distance(self._geom_arr[idx[k]].exterior, geom))
        return d

    def bounds_clearance(self, pts: np.ndarray, robot_radius: float) -> float:
        """Smallest distance (mm) between the robot disk at points ``pts`` and the bounds' edges
        (negative when the disk leaves the bounds); inf without bounds."""
        if self.bounds is None or len(pts) == 0:
            return math.inf
        b = self.bounds
        m = np.minimum.reduce([pts[:, 0] - b.xmin, b.xmax - pts[:, 0], pts[:, 1] - b.ymin, b.ymax - pts[:, 1]])
        return float(m.min() - robot_radius)

    def point_clearance(self, p: Point, robot_radius: float) -> tuple[float, str | None]:
        """Clearance of the robot disk centred at ``p`` (obstacles and bounds)."""
        c, oid = self.clearance(ShapelyPoint(p), robot_radius)
        bc = self.bounds_clearance(np.array([p], dtype=float), robot_radius)
        if bc < c:
            return bc, "bounds"
        return c, oid

    def _near_clearance(self, geom, robot_radius: float, reach: float) -> float:
        """Clearance of the robot disk swept along ``geom`` (obstacles within ``reach`` of it,
        STRtree, and the bounds); inf when nothing is that near."""
        c, _ = self.clearance(geom, robot_radius, reach=reach)
        pts = np.asarray(geom.coords, dtype=float) if hasattr(geom, "coords") else np.zeros((0, 2))
        return min(c, self.bounds_clearance(pts, robot_radius))

    def escape(self, p: Point, robot_radius: float, want_mm: float, max_mm: float = 150.0,
               step_mm: float = 1.0) -> tuple[Point, float] | None:
        """A short straight move out of contact: when the robot disk at ``p`` has less than
        ``want_mm`` of clearance (obstacles and bounds), the point ``q`` on the straight line
        along the escape direction (the clearance's gradient, away from what is nearest) where
        the clearance reaches ``want_mm``, at most ``max_mm`` away, with the clearance there:
        ``(q, clearance)``. The disk swept from ``p`` to ``q`` never comes closer to anything
        than it is at ``p``. None when ``p`` already has ``want_mm`` or no such move exists (e.g.
        wedged between two obstacles). Cheap on large maps (only obstacles near ``p`` are looked
        at). Units: mm."""
        reach = max(want_mm, 0.0) + max_mm + 1.0

        def at(q: Point) -> float:
            return self._near_clearance(ShapelyPoint(q), robot_radius, reach)

        c0 = at(p)
        if not math.isfinite(c0) or c0 >= want_mm:
            return None
        h = 0.25
        gx = (at((p[0] + h, p[1])) - at((p[0] - h, p[1]))) / (2 * h)
        gy = (at((p[0], p[1] + h)) - at((p[0], p[1] - h))) / (2 * h)
        norm = math.hypot(gx, gy)
        if not norm > 1e-6:
            return None
        ux, uy = gx / norm, gy / norm
        d, c = 0.0, c0
        while c < want_mm and d < max_mm:
            # the clearance grows at most 1 mm per mm moved: step by what is missing
            d = min(d + max(want_mm - c, step_mm), max_mm)
            c = at((p[0] + d * ux, p[1] + d * uy))
        if c < want_mm:
            return None
        q = (p[0] + d * ux, p[1] + d * uy)
        if self._near_clearance(LineString([p, q]), robot_radius, reach) < min(c0, 0.0) - 1e-6:
            return None  # the move would graze something else on the way
        return q, c


def polyline_geometry(pts: Sequence[Point] | np.ndarray):
    """A shapely geometry for a sampled path (a Point if it has a single distinct point)."""
    arr = np.asarray(pts, dtype=float)
    if len(arr) == 1 or (len(arr) > 1 and np.allclose(arr, arr[0])):
        return ShapelyPoint(arr[0])
    return LineString(arr)
