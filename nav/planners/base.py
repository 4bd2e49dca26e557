"""The planner interface (Nav2's ``nav2_core::GlobalPlanner`` in spirit).

A planner gets the map, the robot and the margin at construction and answers
``compute(start, goal) -> RawPlan`` (exact line/arc geometry plus the strategy's annotations),
or raises a :mod:`nav.errors` exception. It does not validate, time or sample: the caller
(:func:`nav.planning.plan`) does, once, for every planner alike. Units: mm.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field

from nav.robot import KHEPERA_IV, Robot
from nav.segments import Segment
from nav.world import Map

Point = tuple[float, float]


@dataclass(frozen=True, slots=True)
class DangerCircle:
    """The paper's dangerous circle: centre (a turning point) and radius R_D = R_r + delta (mm)."""

    center: Point
    radius: float

    def to_dict(self) -> dict:
        return {"center": [self.center[0], self.center[1]], "radius": self.radius}


@dataclass(frozen=True, slots=True)
class FreeSegment:
    """A free segment between facing endpoints of two successive obstacles (paper eqs. 2-3).

    ``width_mm`` is the gap S_P between the two obstacles; ``safe`` is S_P >= D_r."""

    a: Point
    b: Point
    width_mm: float
    safe: bool
    obstacles: tuple[str, str] = ("", "")

    def to_dict(self) -> dict:
        return {
            "a": [self.a[0], self.a[1]],
            "b": [self.b[0], self.b[1]],
            "width_mm": self.width_mm,
            "safe": self.safe,
            "obstacles": list(self.obstacles),
        }


@dataclass(frozen=True, slots=True)
class RawPlan:
    """What a planner produces: the exact pieces from start to goal and its annotations."""

    segments: tuple[Segment, ...]
    turning_points: tuple[Point, ...] = ()
    danger_circles: tuple[DangerCircle, ...] = ()
    free_segments: tuple[FreeSegment, ...] = ()
    notes: dict = field(default_factory=dict)


class Planner(abc.ABC):
    """Base class: parameters at construction, one ``compute`` method."""

    name: str = "abstract"

    def __init__(self, world: Map, robot: Robot = KHEPERA_IV, margin_mm: float = 10.0):
        if not (margin_mm >= 0.0) or margin_mm == float("inf"):
            raise ValueError(f"margin_mm must be a finite number >= 0, got {margin_mm!r}")
        self.world = world
        self.robot = robot
        self.margin_mm = float(margin_mm)

    @property
    def danger_radius(self) -> float:
        """R_D = R_r + delta (mm)."""
        return self.robot.radius_mm + self.margin_mm

    @abc.abstractmethod
    def compute(self, start: Point, goal: Point) -> RawPlan:
        """Plan from ``start`` to ``goal`` (mm). Raise NoPath & co. on failure."""
