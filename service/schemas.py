"""Pydantic API schemas and their conversion to and from nav's plain types.

``nav`` and ``hal`` never see pydantic: requests are validated here (structure, finite numbers,
ranges), then turned into plain tuples and :class:`nav.world.Map` objects; responses are the
plain dicts nav builds (``PlanResult.to_dict()``) or the service's Mission document.

Maps are validated by :meth:`nav.world.Map.from_dict` (its messages name the obstacle), so the
schema of a Map document here is deliberately loose (any JSON object): a bad map gives
``422 {"detail": {"code": "invalid_map", "message": "obstacle '3'.radius: must be > 0, ..."}}``.
Units: mm, mm/s, rad.
"""

from __future__ import annotations

import math
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, RootModel, model_validator

from service.errors import ApiError

__all__ = [
    "ErrorBody",
    "MapDocument",
    "MissionRequest",
    "PlanRequest",
    "Pose",
    "RobotPoseRequest",
    "goal_tuple",
    "map_from_doc",
]

_EXAMPLE_MAP = {
    "name": "paper-table-1",
    "bounds": {"xmin": -500, "ymin": -500, "xmax": 4500, "ymax": 4500},
    "obstacles": [
        {"id": "1", "kind": "circle", "center": [1500, 2000], "radius": 450},
        {"id": "wall", "kind": "polygon", "points": [[0, 3000], [1000, 3000], [1000, 3050], [0, 3050]]},
    ],
}


class _Model(BaseModel):
    # NaN / Infinity (which Python's JSON parser accepts) are refused on every float field
    model_config = ConfigDict(allow_inf_nan=False)


class ErrorDetail(_Model):
    code: str
    message: str


class ErrorBody(_Model):
    """Every error the service itself reports (FastAPI's validation errors keep their shape)."""

    detail: ErrorDetail


class Pose(_Model):
    """A point with an optional heading: ``{"x": mm, "y": mm, "theta": rad?}``; ``[x, y]`` and
    ``[x, y, theta]`` are accepted too."""

    x: float = Field(..., description="mm")
    y: float = Field(..., description="mm")
    theta: float | None = Field(None, description="rad, counter-clockwise from +x")

    @model_validator(mode="before")
    @classmethod
    def _from_list(cls, v: Any) -> Any:
        if isinstance(v, (list, tuple)):
            if len(v) not in (2, 3):
                raise ValueError(f"expected [x, y] or [x, y, theta], got {len(v)} numbers")
            return {"x": v[0], "y": v[1], **({"theta": v[2]} if len(v) == 3 else {})}
        return v

    def to_dict(self) -> dict:
        return {"x": self.x, "y": self.y, "theta": self.theta}


class MapDocument(RootModel[dict[str, Any]]):
    """A Map document of CONTRACT.md (validated by the service, see the module docstring)."""

    model_config = ConfigDict(json_schema_extra={"example": _EXAMPLE_MAP})


class _MapRef(_Model):
    map: dict[str, Any] | None = Field(None, description="an inline Map document", examples=[_EXAMPLE_MAP])
    map_id: str | None = Field(None, max_length=200, description="the id of a map stored with POST /maps")

    @model_validator(mode="after")
    def _one_map(self):
        if (self.map is None) == (self.map_id is None):
            raise ValueError("give exactly one of 'map' (a Map document) or 'map_id'")
        return self


class PlanRequest(_MapRef):
    """``POST /plan``: plans, nothing moves. Without ``start``, from the robot's pose."""

    start: Pose | None = Field(None, description="default: the robot's current odometry pose")
    goal: Pose
    planner: str = Field("auto", max_length=100, description="auto, turning_point, free_segments, optimal")
    margin_mm: float | None = Field(None, ge=0, le=1000, description="safety margin added to the robot radius")


class MissionRequest(_MapRef):
    """``POST /missions``: plan from the robot's current pose to ``goal`` and drive there."""

    goal: Pose
    planner: str = Field("auto", max_length=100)
    speed_mm_s: float | None = Field(None, gt=0, description="cruise speed (default: the service's, 200)")
    tolerance_mm: float | None = Field(None, gt=0, le=5000, description="goal tolerance (default 20)")
    margin_mm: float | None = Field(None, ge=0, le=1000, description="planning margin (default 10)")
    controller: Literal["smc", "kanayama"] | None = Field(None, description="tracking controller (default smc)")
    preempt: bool = Field(False, description="cancel the active mission instead of refusing with 409")


class RobotPoseRequest(_Model):
    """``POST /robot/pose``: set the odometry pose (sim: teleports the simulated robot)."""

    x: float
    y: float
    theta: float = 0.0


# -- conversions to nav ------------------------------------------------------------------------
def map_from_doc(doc: Any, limits) -> "Any":
    """A validated :class:`nav.world.Map` or ``ApiError(422, "invalid_map")`` naming the problem."""
    from nav.world import Map, MapError

    try:
        return Map.from_dict(doc, limits)
    except MapError as exc:
        raise ApiError(422, "invalid_map", str(exc)) from None
    except (TypeError, ValueError, OverflowError) as exc:  # defensive: shapely on odd input
        raise ApiError(422, "invalid_map", f"map: {exc}") from None


def goal_tuple(p: Pose) -> tuple[float, float]:
    return (float(p.x), float(p.y))


def check_planner(name: str) -> str:
    from nav.planning import PLANNERS

    if name not in PLANNERS:
        raise ApiError(422, "unknown_planner", f"unknown planner {name!r}; known: {', '.join(PLANNERS)}")
    return name


def finite_or_none(x: Any) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None
