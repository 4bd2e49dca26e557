"""The paper's scenarios (Tables 1 to 5, sections 5.1 to 5.3), shipped with the package.

``nav/data/paper.json`` is a copy of the project's ``shared/scenarios/paper.json``: obstacle
centres from the paper (centimetres, written in mm), every obstacle a circle of radius 450 mm,
start pose (200, 0, pi/4); its ``about`` field gives the reasons for those assumptions.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

from nav.world import Map


@dataclass(frozen=True)
class Scenario:
    name: str
    map: Map
    goals: tuple[tuple[float, float], ...]
    paper_reports: str
    map_doc: dict


@lru_cache(maxsize=1)
def _doc() -> dict:
    return json.loads(resources.files("nav").joinpath("data/paper.json").read_text(encoding="utf-8"))


def start_pose() -> tuple[float, float, float]:
    """The paper's initial configuration (x mm, y mm, theta rad)."""
    s = _doc()["start"]
    return (float(s[0]), float(s[1]), float(s[2]))


def scenarios() -> dict[str, Scenario]:
    out = {}
    for s in _doc()["scenarios"]:
        out[s["name"]] = Scenario(
            s["name"], Map.from_dict(s["map"]), tuple(tuple(map(float, g)) for g in s["goals"]), s["paper_reports"], s["map"]
        )
    return out


def scenario(name: str) -> Scenario:
    """A scenario by name (``table-1`` ... ``table-5``); KeyError lists the names."""
    all_ = scenarios()
    if name not in all_:
        raise KeyError(f"unknown scenario {name!r}; known: {', '.join(all_)}")
    return all_[name]
