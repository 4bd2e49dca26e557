"""Test support: :class:`KinematicRobot`, an in-process HAL backend (the paper's equation (1)
integrated in a background thread), for fast tests of the service without processes.

    robot = KinematicRobot(pose=(200, 0, math.pi / 4))
    app = create_app(settings, backend=robot, zenoh_enabled=False)

``online = False`` stops its odometry (the service then sees it stale); ``wheel_gain`` scales
the wheel speeds it obeys (0: the robot is stuck); ``drift_mm_s`` pushes it sideways.
"""

from __future__ import annotations

import math
import threading
import time

from hal.base import BackendInfo, RobotInterface, RobotState, WheelCommand
from nav.kinematics import integrate_pose, wheels_to_unicycle
from nav.robot import KHEPERA_IV

__all__ = ["KinematicRobot"]


class KinematicRobot(RobotInterface):
    name = "kinematic"

    def __init__(self, pose=(0.0, 0.0, 0.0), rate_hz: float = 200.0, wheel_distance_mm: float = KHEPERA_IV.wheel_distance_mm,
                 deadman_s: float = 0.25) -> None:
        self.x, self.y, self.theta = (float(v) for v in pose)
        self.L = wheel_distance_mm
        self.period = 1.0 / rate_hz
        self.deadman_s = deadman_s
        self.online = True
        self.wheel_gain = 1.0
        self.drift_mm_s = 0.0
        self.commands: list[tuple[float, float, float]] = []  # (monotonic, vl, vr)
        self._cmd = (0.0, 0.0)
        self._cmd_t = 0.0
        self._state: RobotState | None = None
        self._seq = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # lifecycle
    def connect(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="kinematic-robot", daemon=True)
            self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None

    # interface
    def read(self) -> RobotState | None:
        with self._lock:
            return self._state

    def write(self, command: WheelCommand) -> None:
        now = time.monotonic()
        with self._lock:
            self._cmd = (float(command.vl), float(command.vr))
            self._cmd_t = now
            self.commands.append((now, self._cmd[0], self._cmd[1]))

    @property
    def connected(self) -> bool:
        return self.online and self._state is not None

    def info(self) -> BackendInfo:
        return BackendInfo(self.name, self.connected, {"pose": [self.x, self.y, self.theta]})

    def set_pose(self, x: float, y: float, theta: float = 0.0, timeout: float = 0.0):
        with self._lock:
            self.x, self.y, self.theta = float(x), float(y), float(theta)
        return self.x, self.y, self.theta

    @property
    def wheels(self) -> tuple[float, float]:
        with self._lock:
            return self._cmd

    # the robot
    def _run(self) -> None:
        last = time.monotonic()
        while not self._stop.wait(self.period):
            now = time.monotonic()
            dt = now - last
            last = now
            with self._lock:
                vl, vr = self._cmd
                if self.deadman_s and now - self._cmd_t > self.deadman_s:
                    vl = vr = 0.0
                vl, vr = vl * self.wheel_gain, vr * self.wheel_gain
                self.x, self.y, self.theta = integrate_pose(self.x, self.y, self.theta, vl, vr, self.L, dt)
                if self.drift_mm_s:
                    self.x += -math.sin(self.theta) * self.drift_mm_s * dt
                    self.y += math.cos(self.theta) * self.drift_mm_s * dt
                if self.online:
                    self._seq += 1
                    v, w = wheels_to_unicycle(vl, vr, self.L)
                    self._state = RobotState(self.x, self.y, self.theta, v, w, vl, vr, self._seq, time.time(), now)
