"""The tracking controller interface (Nav2's ``nav2_core::Controller::computeVelocityCommands``
in spirit) and the pieces every controller shares.

A controller gets its parameters (gains, robot) at construction and answers, once per control
tick, ``compute_command(pose, velocity, reference) -> Command``: the commanded unicycle speeds,
the wheel speeds of the paper's equation (5) saturated to the robot's limit, and the tracking
errors of equation (4) for telemetry. :func:`step` is the one code path of a control tick,
shared by the offline simulator (:mod:`nav.tracking.simulate`) and the service's control loop.

Units: mm, mm/s, rad, rad/s, s.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass

from nav.kinematics import saturate_wheels, unicycle_to_wheels, wrap_angle
from nav.robot import KHEPERA_IV, Robot
from nav.tracking.reference import Reference, RefState

Pose = tuple[float, float, float]  # x (mm), y (mm), theta (rad)
Velocity = tuple[float, float]  # v (mm/s), w (rad/s)


@dataclass(frozen=True, slots=True)
class Command:
    """One control tick's output.

    v (mm/s), w (rad/s): the unicycle command actually sent (after wheel saturation, so that
    ``(vl, vr)`` is equation (5) of ``(v, w)``); vl, vr (mm/s): left and right wheel speeds;
    xe, ye (mm), thetae (rad): tracking errors of equation (4); s1 (mm), s2 (rad): the sliding
    surfaces of equation (7) (controllers without surfaces report 0); ``saturated``: the wheel
    speeds were scaled down to the robot's limit.
    """

    v: float
    w: float
    vl: float
    vr: float
    xe: float
    ye: float
    thetae: float
    s1: float
    s2: float
    saturated: bool

    def to_dict(self) -> dict:
        return {
            "v": self.v,
            "w": self.w,
            "vl": self.vl,
            "vr": self.vr,
            "xe": self.xe,
            "ye": self.ye,
            "thetae": self.thetae,
            "s1": self.s1,
            "s2": self.s2,
            "saturated": self.saturated,
        }


def tracking_error(pose: Pose, ref: RefState) -> tuple[float, float, float]:
    """Equation (4): the reference pose seen from the robot's frame.

    x_e = cos(theta)(x_r - x) + sin(theta)(y_r - y)   (mm, ahead of the robot > 0)
    y_e = -sin(theta)(x_r - x) + cos(theta)(y_r - y)  (mm, to the robot's left > 0)
    theta_e = theta_r - theta, wrapped to (-pi, pi]    (rad)
    """
    x, y, th = pose
    dx, dy = ref.x - x, ref.y - y
    c, s = math.cos(th), math.sin(th)
    return c * dx + s * dy, -s * dx + c * dy, wrap_angle(ref.theta - th)


class Controller(abc.ABC):
    """Base class: parameters at construction, one ``compute_command`` per control tick."""

    name: str = "abstract"

    def __init__(self, robot: Robot = KHEPERA_IV) -> None:
        self.robot = robot

    @abc.abstractmethod
    def compute_command(self, pose: Pose, velocity: Velocity, reference: RefState) -> Command:
        """The command for the robot at ``pose`` (x mm, y mm, theta rad) moving at ``velocity``
        (v mm/s, w rad/s), tracking ``reference``."""

    def reset(self) -> None:
        """Forget any internal state (none for the controllers here); called at mission start."""

    def _command(
        self, v: float, w: float, xe: float, ye: float, thetae: float, s1: float = 0.0, s2: float = 0.0
    ) -> Command:
        """Equation (5) and the wheel saturation that keeps the ratio (hence the curvature)."""
        if not (math.isfinite(v) and math.isfinite(w)):
            v, w = 0.0, 0.0
        vl, vr = unicycle_to_wheels(v, w, self.robot.wheel_distance_mm)
        vl, vr, sat = saturate_wheels(vl, vr, self.robot.max_wheel_speed_mm_s)
        if sat:
            v = 0.5 * (vl + vr)
            w = (vr - vl) / self.robot.wheel_distance_mm
        return Command(v, w, vl, vr, xe, ye, thetae, s1, s2, sat)


def step(
    controller: Controller, reference: Reference, t: float, pose: Pose, velocity: Velocity = (0.0, 0.0)
) -> tuple[RefState, Command]:
    """One control tick: the reference at time ``t`` (s since the mission's start) and the
    controller's command for the robot at ``pose``. The simulator and the service both call
    this; after the reference's end it keeps steering toward the path's final point."""
    ref = reference.sample(t)
    return ref, controller.compute_command(pose, velocity, ref)


def make_controller(controller: "str | Controller", robot: Robot = KHEPERA_IV) -> Controller:
    """A controller by name (``smc``, ``kanayama``) with default gains, or the one given."""
    if isinstance(controller, Controller):
        return controller
    from nav.tracking.kanayama import KanayamaController
    from nav.tracking.smc import SlidingModeController

    names = {"smc": SlidingModeController, "kanayama": KanayamaController}
    if controller not in names:
        raise ValueError(f"unknown controller {controller!r}; known: {', '.join(names)}")
    return names[controller](robot=robot)


CONTROLLERS = ("smc", "kanayama")
