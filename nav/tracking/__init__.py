"""Trajectory tracking (paper section 4): the time-parameterised reference, the controller
interface, the paper's sliding mode controller, Kanayama's baseline and the offline closed-loop
simulator. Units: mm, mm/s, rad, rad/s, s."""

from nav.tracking.base import CONTROLLERS, Command, Controller, make_controller, step, tracking_error
from nav.tracking.kanayama import KanayamaController, KanayamaParams
from nav.tracking.reference import Reference, RefState
from nav.tracking.simulate import SimResult, simulate
from nav.tracking.smc import SlidingModeController, SMCParams, sat

__all__ = [
    "CONTROLLERS",
    "Command",
    "Controller",
    "KanayamaController",
    "KanayamaParams",
    "RefState",
    "Reference",
    "SMCParams",
    "SimResult",
    "SlidingModeController",
    "make_controller",
    "sat",
    "simulate",
    "step",
    "tracking_error",
]
