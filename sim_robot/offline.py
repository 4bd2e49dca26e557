"""Offline runs in a dynamic world, faster than real time (``khepera-nav simulate --world``).

The simulator's physics and sensors (:class:`sim_robot.sim.Simulator` with a
:class:`sim_robot.world.World`) and a *driver* policy run on one :class:`nav.clock.ManualClock`,
without Zenoh: the physics at ``physics_hz`` (200 Hz), the control tick at ``control_hz``
(50 Hz), the odometry sampled for the controller at ``odom_hz`` (50 Hz, the rate ``sim_robot``
publishes ``khepera/odom`` at), the IR ring and the ultrasonic sensors at their publication rates
(10 Hz each, ``sim_robot --proximity-hz / --ultrasonic-hz``). What a driver receives is what the
service receives from the HAL: the odometry (dead reckoning from the simulated encoders, *not*
the truth) as a :class:`nav.mission.RobotSample`, and the sensor readings with their stamps. The
truth (robot, movers, contacts) is only recorded for the result and the plot.

Drivers (:data:`DRIVERS`):

* ``blind`` -- the mission pipeline as the service runs it today (:class:`nav.mission.MissionRun`
  on a path planned on the *known* map, the service's goal and progress checkers): it drives the
  plan and ignores the sensors;
* ``braitenberg`` -- a purely reactive avoider on the IR ring heading for the goal (our own
  weights, see :class:`BraitenbergDriver`): the baseline the Khepera community commonly ships;
* ``full`` -- the mission pipeline with perception, replanning and the safety monitor. It feeds
  every sensor reading and contact to the run (:class:`PipelineDriver`); as long as this tree has
  no perception layer (:func:`dynamic_parts` None), it drives like ``blind`` and its result
  says ``"perception": false``.

Contacts are the simulator's (:meth:`Simulator.pop_contacts`): ``contacts`` counts the
robot-at-fault ones (``robot_speed_toward_mm_s > FAULT_MM_S``, 1 mm/s, the mission pipeline's
rule), ``contacts_total`` all of them. A run
with any contact never ends ``succeeded``: it ends ``failed`` with code ``contact``.
Deterministic: the same world, start, goal, known map, driver and seed give the same result.
Units: mm, mm/s, rad, s.
"""

from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass, field, replace
from typing import Sequence

from nav.clock import ManualClock
from nav.kinematics import unicycle_to_wheels, wrap_angle
from nav.mission import (GoalChecker, MissionRun, Outcome, ProgressChecker, RobotSample, RunConfig,
                         mission_controller, mission_reference, mission_result)
from nav.robot import KHEPERA_IV, Robot
from nav.world import Map
from sim_robot.sim import IR_BEARINGS_RAD, Simulator
from sim_robot.world import World

#: a contact is the robot's fault when its speed toward the thing exceeds this (mm/s): the rule of
#: ``MissionRun.contact_fault_mm_s`` (the service's too); a robot turning on the spot or creeping
#: at under 1 mm/s while a mover walks into it is not driving into it
FAULT_MM_S = 1.0

__all__ = ["DRIVERS", "BlindDriver", "BraitenbergDriver", "Driver", "OfflineConfig", "OfflineResult",
           "PipelineDriver", "dynamic_parts", "known_nothing", "make_driver", "plot_offline", "run_offline", "static_world"]


@dataclass(frozen=True)
class OfflineConfig:
    """Rates (Hz), the mission's settings (the service's defaults: mm, mm/s, mm/s^2, s) and the
    seed of the simulator's noise. ``max_time_s`` None: the reference's duration times 2 plus
    30 s (60 s for a driver without a reference)."""

    control_hz: float = 50.0
    physics_hz: float = 200.0
    odom_hz: float = 50.0
    proximity_hz: float = 10.0
    ultrasonic_hz: float = 10.0
    track_hz: float = 10.0  # how often the truth (robot, movers) is recorded for the plot
    speed_mm_s: float = 200.0
    accel_mm_s2: float = 300.0
    tolerance_mm: float = 20.0
    margin_mm: float = 10.0
    planner: str = "auto"
    controller: str = "smc"
    diverge_mm: float = 150.0
    goal_timeout_s: float = 20.0
    block_timeout_s: float = 30.0
    max_time_s: float | None = None
    seed: int = 0
    slip_std: float = 0.0
    #: the replanner's planning budget (s of wall time). The service's is a fraction of a control
    #: period; offline a wall-clock limit would make the outcome depend on the machine's load
    #: (a planning cut short on a busy core), so it is generous here and the latency measured
    #: (the replan_latency_ms figures) says whether it would have fitted. None: the replanner's.
    replan_budget_s: float | None = 1.0
    #: the replan latency (``MissionRun.replan_latencies_ms``): the triggering reading's age on the
    #: simulated clock when the tick that uses it starts, plus that tick's compute up to the command
    #: on the new path, measured as the thread's CPU time (True: what it costs on a core of its
    #: own; on the shared machine wall time also counts the other processes' time slices) or wall
    #: time (False)
    latency_cpu_time: bool = True
    #: Python's garbage collection as the service's control loop does it (``loop_gc``, the
    #: default there): the automatic collection off during the run, the young generation
    #: collected after every control tick and the middle one every 10 ticks, outside the tick's
    #: measured compute (True); or automatic (False: a collection of the old generation, tens of
    #: milliseconds, then lands inside whichever tick allocates past the threshold)
    manage_gc: bool = True


@dataclass
class DriverContext:
    """What a driver is told at the start: the map the robot knows, the start pose (x, y mm,
    theta rad), the goal (x, y mm) and optional heading, the settings, the run's clock."""

    known_map: Map
    start: tuple[float, float, float]
    goal: tuple[float, float]
    goal_theta: float | None
    cfg: OfflineConfig
    clock: ManualClock
    robot: Robot = KHEPERA_IV


class Driver:
    """A driving policy. The harness calls :meth:`begin` once, then per control tick the
    readings that arrived (:meth:`odometry`, :meth:`proximity`, :meth:`ultrasonic`) and
    :meth:`tick`, which returns the wheel speeds (vl, vr mm/s). The driver ends the run by
    setting :attr:`outcome`; the harness ends it on ``max_time_s`` with :meth:`end`."""

    name = "driver"
    uses_proximity = False
    uses_ultrasonic = False

    def __init__(self) -> None:
        self.outcome: Outcome | None = None
        self.sample: RobotSample | None = None
        self.path_doc: dict | None = None
        self.t0: float | None = None

    def begin(self, ctx: DriverContext) -> None:
        self.ctx = ctx

    def odometry(self, sample: RobotSample) -> None:
        self.sample = sample

    def proximity(self, stamp: float, values: Sequence[int]) -> None:  # noqa: B027 - optional
        pass

    def ultrasonic(self, stamp: float, ranges_mm: Sequence[float | None]) -> None:  # noqa: B027
        pass

    def contact(self, event: dict) -> None:  # noqa: B027 - optional
        """A contact the backend reported (``sim/contact``'s fields; the service gets them too)."""

    def tick(self, now: float) -> tuple[float, float]:
        raise NotImplementedError

    def end(self, state: str, code: str | None, message: str | None, now: float) -> None:
        if self.outcome is None:
            self.outcome = Outcome(state, code, message, now, self.ctx.clock.time())

    def mission_time(self, now: float) -> float:
        return 0.0 if self.t0 is None else max(now - self.t0, 0.0)

    def reference_duration_s(self) -> float | None:
        return None

    def stats(self) -> dict:
        """``replans``, ``blocked_s``, ``waiting``, ``replan_latencies_s`` (list) and
        ``perception`` (does this driver see unknown obstacles with a perception layer)."""
        return {"replans": 0, "blocked_s": 0.0, "waiting": False, "replan_latencies_s": [], "perception": False}

    def sensed_obstacles(self) -> list[dict]:
        """What the driver believes is around it (the ``khepera/perception/obstacles`` items)."""
        return []

    def result_fields(self, final_pose: tuple[float, float, float]) -> dict:
        """The driver's view of the end: ``reached``, ``final_error_mm`` (from the pose the
        driver believes, the odometry) and tracking statistics when it has them."""
        gx, gy = self.ctx.goal
        err = math.hypot(final_pose[0] - gx, final_pose[1] - gy)
        return {"reached": err < self.ctx.cfg.tolerance_mm, "final_error_mm": err}


class BlindDriver(Driver):
    """The mission pipeline as the service runs it (service/missions.py): plan on the known map
    from the start (:func:`nav.tracking.reference.plan_backing_out`), the reference
    (:func:`nav.mission.mission_reference`), the controller (:func:`nav.mission.mission_controller`),
    ``GoalChecker(tolerance)``, ``ProgressChecker(diverge_mm, goal_timeout_s)``, one
    :meth:`MissionRun.tick` per control period on the newest odometry sample. Sensors ignored."""

    name = "blind"

    def __init__(self) -> None:
        super().__init__()
        self.run: MissionRun | None = None

    def _make_run(self, ctx: DriverContext, reference, move, res) -> MissionRun:
        cfg = ctx.cfg
        return MissionRun(
            "offline", reference, mission_controller(cfg.controller, cfg.speed_mm_s, ctx.robot),
            ctx.goal, ctx.goal_theta,
            goal_checker=GoalChecker(tolerance_mm=cfg.tolerance_mm),
            progress_checker=ProgressChecker(diverge_mm=cfg.diverge_mm, goal_timeout_s=cfg.goal_timeout_s),
            config=RunConfig(trace_period_s=0.1, state_period_s=0.2),
            robot=ctx.robot, world=ctx.known_map, clock=ctx.clock, back_out=move,
        )

    def begin(self, ctx: DriverContext) -> None:
        from nav.tracking.reference import plan_backing_out

        super().begin(ctx)
        cfg = ctx.cfg
        move, res, doc = plan_backing_out(ctx.known_map, ctx.start[:2], ctx.goal, cfg.planner, ctx.robot,
                                          cfg.margin_mm)
        self.path_doc = doc
        if not res.ok:
            self.end("failed", "no_path", f"the planner found no collision-free path on the known map "
                     f"({res.status}: {res.reason})", ctx.clock.monotonic())
            return
        reference = mission_reference(res.segments, ctx.start, cfg.speed_mm_s, cfg.accel_mm_s2, cfg.tolerance_mm,
                                      ctx.robot, back_out=move)
        self.run = self._make_run(ctx, reference, move, res)

    def reference_duration_s(self) -> float | None:
        return None if self.run is None else self.run.reference.duration_s

    def tick(self, now: float) -> tuple[float, float]:
        if self.run is None or self.sample is None:
            return 0.0, 0.0
        if self.t0 is None:
            self.t0 = now
        vl, vr = self.run.tick(self.sample, now)
        if self.run.outcome is not None:
            self.outcome = self.run.outcome
            return 0.0, 0.0
        return vl, vr

    def end(self, state: str, code: str | None, message: str | None, now: float) -> None:
        if self.run is not None:
            self.outcome = self.run.end(state, code, message, now)
        else:
            super().end(state, code, message, now)

    def mission_time(self, now: float) -> float:
        return self.run.mission_time(now) if self.run is not None else 0.0

    def result_fields(self, final_pose: tuple[float, float, float]) -> dict:
        if self.run is None:
            return super().result_fields(final_pose)
        r = mission_result(self.run, final_pose)
        return {"reached": r.reached, "final_error_mm": r.final_error_mm,
                "max_lateral_error_mm": r.max_lateral_error_mm, "rms_lateral_error_mm": r.rms_lateral_error_mm,
                "known_map_clearance_mm": r.min_clearance_mm}


def dynamic_parts(ctx: DriverContext) -> dict | None:
    """The perception, replanner and safety monitor of a mission, built by the function the
    service uses (``nav.mission.replan.dynamic_parts``, issue 12's perception work) with the
    mission's settings, as :class:`nav.mission.MissionRun` keyword arguments; None while this
    tree has no such layer (the ``full`` driver then drives blind). The replanner's wall-clock
    budget is ``ctx.cfg.replan_budget_s`` (see :class:`OfflineConfig`)."""
    try:
        from nav.mission.replan import dynamic_parts as service_parts
    except ImportError:
        return None
    cfg = ctx.cfg
    parts = service_parts(ctx.known_map, ctx.goal, cfg.planner, ctx.robot, cfg.margin_mm, cfg.speed_mm_s,
                          cfg.accel_mm_s2, cfg.tolerance_mm)
    if cfg.replan_budget_s is not None and parts.replanner is not None:
        parts.replanner.budget_s = float(cfg.replan_budget_s)
    return {**parts.kwargs(), "block_timeout_s": cfg.block_timeout_s}


class PipelineDriver(BlindDriver):
    """The mission pipeline with perception, replanning and the safety monitor
    (:func:`dynamic_parts`): the run is fed every IR and ultrasonic reading with its stamp
    (``run.feed_proximity(stamp, values)``, ``run.feed_ultrasonic(stamp, ranges_mm)``) and every
    contact (``run.note_contact(speed_toward)``), as the service's control loop feeds it; its
    statistics (``replans``, ``blocked_s``, ``waiting``, ``replan_latencies_ms``) and sensed
    obstacles (``run.sensed(now)``) are read back. Without those parts in this tree it is
    :class:`BlindDriver` (``stats()["perception"]`` False)."""

    name = "full"
    uses_proximity = True
    uses_ultrasonic = True

    def __init__(self) -> None:
        super().__init__()
        self.perception = False
        self._now = 0.0

    def _make_run(self, ctx: DriverContext, reference, move, res) -> MissionRun:
        cfg = ctx.cfg
        parts = dynamic_parts(ctx)
        if parts is None:
            return super()._make_run(ctx, reference, move, res)
        self.perception = True
        return MissionRun(
            "offline", reference, mission_controller(cfg.controller, cfg.speed_mm_s, ctx.robot),
            ctx.goal, ctx.goal_theta,
            goal_checker=GoalChecker(tolerance_mm=cfg.tolerance_mm),
            progress_checker=ProgressChecker(diverge_mm=cfg.diverge_mm, goal_timeout_s=cfg.goal_timeout_s),
            config=RunConfig(trace_period_s=0.1, state_period_s=0.2),
            robot=ctx.robot, world=ctx.known_map, clock=ctx.clock, back_out=move,
            compute_clock=_time.thread_time if cfg.latency_cpu_time else _time.perf_counter, **parts,
        )

    def proximity(self, stamp: float, values: Sequence[int]) -> None:
        if self.perception:
            self.run.feed_proximity(stamp, list(values))  # type: ignore[union-attr]

    def ultrasonic(self, stamp: float, ranges_mm: Sequence[float | None]) -> None:
        if self.perception:
            self.run.feed_ultrasonic(stamp, list(ranges_mm))  # type: ignore[union-attr]

    def contact(self, event: dict) -> None:
        if self.perception:
            self.run.note_contact(event.get("robot_speed_toward_mm_s"))  # type: ignore[union-attr]

    def tick(self, now: float) -> tuple[float, float]:
        self._now = now
        return super().tick(now)

    def stats(self) -> dict:
        out = super().stats()
        run = self.run
        if run is None or not self.perception:
            return out
        out.update(perception=True, replans=run.replans, blocked_s=run.blocked_s, waiting=run.waiting,
                   replan_latencies_s=[v / 1e3 for v in run.replan_latencies_ms])
        return out

    def sensed_obstacles(self) -> list[dict]:
        if not self.perception:
            return []
        return [o.to_dict() for o in self.run.sensed(self._now)]  # type: ignore[union-attr]


class BraitenbergDriver(Driver):
    """A purely reactive avoider on the IR ring, heading for the goal (our own design, in the
    spirit of the Braitenberg demos shipped for the Khepera).

    Each control tick, from the newest odometry pose and the newest IR reading (closeness a_i =
    sqrt(value / 1023) in 0..1, i.e. about ``1 - d / 120 mm`` for something d mm from sensor i):

    * goal seeking: turn rate ``w_g = 2.5 e`` (e: bearing of the goal from the heading, rate
      clipped to 2 rad/s), speed ``v_g = v0 max(cos(e), 0.25)`` (never 0: a robot turning on the
      spot between the goal's pull and the ring's push would stay there; slowing near the goal);
    * avoidance (the Braitenberg part, crossed excitatory connections): turn rate
      ``w_a = sum_i K_i a_i`` with K = -1.5 (left 90), -4 (front-left 45), +-5 (front: away from
      the more excited side, to the left on a tie: a side fixed so it does not dither), +4 (front-right), +1.5 (right 90) rad/s,
      and a brake ``v = v_g (1 - 2.5 max(front-left, front, front-right))^+`` on the front three;
    * the goal's pull fades as the ring is excited: ``w = (1 - s) w_g + w_a`` with
      ``s = min(1, 3 max_i a_i)`` over the five front and side sensors.

    It stops (and succeeds) once within the goal tolerance. Without any map, plan or memory it
    can be trapped in a dead end or circle an obstacle: the baseline's known weakness.
    """

    name = "braitenberg"
    uses_proximity = True
    K = (0.0, -1.5, -4.0, 0.0, 4.0, 1.5, 0.0, 0.0)  # ring order: bl, l, fl, f, fr, r, br, b
    K_FRONT = 5.0
    BRAKE = 2.5
    FADE = 3.0

    def __init__(self) -> None:
        super().__init__()
        self.ir = [0.0] * len(IR_BEARINGS_RAD)
        self.stopping_since: float | None = None

    def proximity(self, stamp: float, values: Sequence[int]) -> None:
        # closeness 1 - d / 120 mm: the square root of the value's fraction (the ring's curve is quadratic)
        self.ir = [math.sqrt(max(0.0, min(1.0, float(v) / 1023.0))) for v in values]

    def tick(self, now: float) -> tuple[float, float]:
        if self.sample is None:
            return 0.0, 0.0
        if self.t0 is None:
            self.t0 = now
        cfg, robot = self.ctx.cfg, self.ctx.robot
        x, y, th = self.sample.pose
        gx, gy = self.ctx.goal
        dist = math.hypot(gx - x, gy - y)
        if self.stopping_since is not None or dist < cfg.tolerance_mm:
            if self.stopping_since is None:
                self.stopping_since = now
            vl, vr = self.sample.wheel_speeds(robot.wheel_distance_mm)
            if max(abs(vl), abs(vr)) < 5.0 or now - self.stopping_since >= 1.0:
                self.end("succeeded", None, None, now)
            return 0.0, 0.0
        a = self.ir
        e = wrap_angle(math.atan2(gy - y, gx - x) - th)
        w_g = max(-2.0, min(2.0, 2.5 * e))
        v0 = min(cfg.speed_mm_s, 40.0 + dist)
        v_g = v0 * max(0.25, math.cos(e))
        w_a = sum(k * ai for k, ai in zip(self.K, a))
        left, right = a[1] + a[2], a[4] + a[5]
        if left > right:
            w_a -= self.K_FRONT * a[3]  # more on the left: turn right
        else:
            w_a += self.K_FRONT * a[3]  # more on the right, or a tie: turn left (a fixed side: no dithering)
        front = max(a[2], a[3], a[4])
        v = v_g * max(0.0, 1.0 - self.BRAKE * front)
        s = min(1.0, self.FADE * max(a[1:6]))
        w = (1.0 - s) * w_g + w_a
        vl, vr = unicycle_to_wheels(v, w, robot.wheel_distance_mm)
        top = robot.max_wheel_speed_mm_s
        m = max(abs(vl), abs(vr))
        if m > top:
            vl, vr = vl * top / m, vr * top / m
        return vl, vr


DRIVERS = {"blind": BlindDriver, "braitenberg": BraitenbergDriver, "full": PipelineDriver}


def make_driver(name: str) -> Driver:
    try:
        return DRIVERS[name]()
    except KeyError:
        raise ValueError(f"unknown driver {name!r} (one of {', '.join(DRIVERS)})") from None


def known_nothing(world: World) -> Map:
    """The map of a robot that knows nothing but the floor: no obstacle, the world's bounds."""
    return Map.build((), world.map.bounds, name=f"{world.name} (nothing known)")


def static_world(world: World) -> World:
    """The same world without its movers."""
    return World(map=world.map, movers=())


@dataclass
class OfflineResult:
    """An offline run: the outcome (after the contact rule), the numbers and the recorded truth.

    ``contacts``: robot-at-fault contacts (``robot_speed_toward_mm_s > FAULT_MM_S``); ``contact_events``:
    all the simulator's contact events; ``track``: (t, x, y) of the true robot; ``odom_track``:
    (x, y) of the odometry; ``movers``: id -> list of (t, x, y, radius); ``sensed``: the last
    sensed obstacles; ``sensed_seen``: every sensed obstacle ever reported (for the plot)."""

    driver: str
    world: World
    known_map: Map
    start: tuple[float, float, float]
    goal: tuple[float, float]
    outcome: Outcome
    reached: bool
    time_s: float
    final_error_mm: float
    truth_final_error_mm: float
    final_pose: tuple[float, float, float]
    contacts: int
    contacts_total: int
    contact_events: list[dict]
    min_clearance_mm: float
    replans: int
    blocked_s: float
    replan_latencies_s: list[float]
    perception: bool
    path_doc: dict | None
    sim_time_s: float
    wall_time_s: float
    extra: dict = field(default_factory=dict)
    track: list[tuple[float, float, float]] = field(default_factory=list)
    odom_track: list[tuple[float, float]] = field(default_factory=list)
    movers: dict[str, list[tuple[float, float, float, float]]] = field(default_factory=dict)
    sensed: list[dict] = field(default_factory=list)
    sensed_seen: list[dict] = field(default_factory=list)

    @property
    def succeeded(self) -> bool:
        return self.outcome.state == "succeeded"

    def latency_ms(self, q: float) -> float | None:
        lat = sorted(self.replan_latencies_s)
        if not lat:
            return None
        i = min(len(lat) - 1, max(0, math.ceil(q * len(lat)) - 1))
        return lat[i] * 1e3

    def to_dict(self, with_path: bool = False) -> dict:
        """The Mission result of the run (docs/simulator.md, "Offline runs")."""
        def r(v, nd=3):
            return None if v is None or not math.isfinite(v) else round(float(v), nd)

        out = {
            "world": self.world.name,
            "driver": self.driver,
            "perception": self.perception,
            "state": self.outcome.state,
            "error": None if self.outcome.code is None else {"code": self.outcome.code,
                                                             "message": self.outcome.message},
            "reached": bool(self.reached),
            "time_s": r(self.time_s),
            "final_error_mm": r(self.final_error_mm),
            "truth_final_error_mm": r(self.truth_final_error_mm),
            "final_pose": {"x": r(self.final_pose[0], 2), "y": r(self.final_pose[1], 2),
                           "theta": r(self.final_pose[2], 5)},
            "contacts": self.contacts,
            "contacts_total": self.contacts_total,
            "contact_events": [{"time": r(c["time"]), "with": c["with"],
                                "robot_speed_toward_mm_s": r(c["robot_speed_toward_mm_s"], 2)}
                               for c in self.contact_events],
            "min_clearance_mm": r(self.min_clearance_mm, 2),
            "replans": self.replans,
            "blocked_s": r(self.blocked_s),
            "replan_latency_ms": {"n": len(self.replan_latencies_s), "p50": r(self.latency_ms(0.5)),
                                  "p99": r(self.latency_ms(0.99))},
            "sensed_obstacles": len(self.sensed),
            "sim_time_s": r(self.sim_time_s),
            "wall_time_s": r(self.wall_time_s),
            **{k: r(v) if isinstance(v, float) else v for k, v in self.extra.items()},
        }
        if with_path:
            out["path"] = self.path_doc
        return out


def run_offline(world: World, start: Sequence[float], goal: Sequence[float], driver: "Driver | str" = "blind",
                known_map: Map | None = None, cfg: OfflineConfig = OfflineConfig(),
                goal_theta: float | None = None, record: bool = True) -> OfflineResult:
    """Run ``driver`` from ``start`` (x, y mm, theta rad) to ``goal`` (x, y mm) in ``world`` (the
    truth), the robot knowing ``known_map`` (default: :func:`known_nothing`). Deterministic for
    the same arguments (``cfg.seed`` seeds the simulator's sensor noise and wheel slip).
    ``cfg.manage_gc``: the garbage collection as the service's control loop does it (automatic
    collection off for the run, restored after)."""
    import gc

    was_enabled = gc.isenabled()
    if cfg.manage_gc:
        gc.disable()
    try:
        return _run_offline(world, start, goal, driver, known_map, cfg, goal_theta, record)
    finally:
        if cfg.manage_gc and was_enabled:
            gc.enable()


def _run_offline(world: World, start: Sequence[float], goal: Sequence[float], driver: "Driver | str",
                 known_map: Map | None, cfg: OfflineConfig, goal_theta: float | None,
                 record: bool) -> OfflineResult:
    import gc

    drv = make_driver(driver) if isinstance(driver, str) else driver
    known = known_map if known_map is not None else known_nothing(world)
    start = tuple(float(v) for v in start)
    goal = (float(goal[0]), float(goal[1]))
    if len(start) != 3 or not all(math.isfinite(v) for v in (*start, *goal)):
        raise ValueError("start must be 3 finite numbers (x, y, theta) and goal 2")
    clock = ManualClock(start_s=0.0)
    sim = Simulator(pose=start, world=world, physics_hz=cfg.physics_hz, noise_seed=cfg.seed, slip_std=cfg.slip_std)
    ctx = DriverContext(known, start, goal, goal_theta, cfg, clock)
    wall0 = _time.perf_counter()
    drv.begin(ctx)
    dt = 1.0 / cfg.control_hz
    ref_T = drv.reference_duration_s()
    max_time = cfg.max_time_s if cfg.max_time_s is not None else (
        2.0 * ref_T + 30.0 if ref_T is not None else 60.0)
    n_max = int(math.ceil(max_time / dt)) + 1

    def every(hz: float) -> int:  # a rate as a whole number of control ticks (at least 1)
        return max(1, int(round(cfg.control_hz / hz))) if hz > 0 else 0

    k_odom, k_ir, k_us, k_track = every(cfg.odom_hz), every(cfg.proximity_hz), every(cfg.ultrasonic_hz), every(
        cfg.track_hz)
    events: list[dict] = []
    track: list[tuple[float, float, float]] = []
    odom_track: list[tuple[float, float]] = []
    movers: dict[str, list] = {m.id: [] for m in world.movers}
    seen: dict[str, dict] = {}
    min_clear = math.inf
    now = 0.0
    k = 0
    while drv.outcome is None:
        now = k * dt  # exact multiples: no drift from summing dt
        clock.set(now)
        sim.advance_to(now)
        for ev in sim.pop_contacts():
            events.append(ev)
            drv.contact(ev)
        c, _ = sim.clearance()
        min_clear = min(min_clear, c)
        if record and k % k_track == 0:
            tx, ty, _ = sim.truth()
            track.append((now, tx, ty))
            for m in sim.world_state()["movers"]:
                movers[m["id"]].append((now, m["center"][0], m["center"][1], m["radius"]))
        if k % k_odom == 0:
            o = sim.odometry()
            drv.odometry(RobotSample((o["x"], o["y"], o["theta"]), (o["v"], o["w"]), now, (o["vl"], o["vr"])))
            if record:
                odom_track.append((o["x"], o["y"]))
        if drv.uses_proximity and k_ir and k % k_ir == 0:
            drv.proximity(now, sim.proximity())
        if drv.uses_ultrasonic and k_us and k % k_us == 0:
            drv.ultrasonic(now, sim.ultrasonic())
        vl, vr = drv.tick(now)
        if not (math.isfinite(vl) and math.isfinite(vr)):
            drv.end("failed", "internal_error", f"the driver commanded non-finite wheel speeds ({vl!r}, {vr!r})", now)
            vl = vr = 0.0
        sim.set_command(vl, vr, now=now)
        if cfg.manage_gc:  # in the tick's slack, as the service's control loop (loop_gc)
            gc.collect(1 if k % 10 == 9 else 0)
        if record and k % k_track == 0:
            for o in drv.sensed_obstacles():
                seen[str(o.get("id"))] = o
        if drv.outcome is not None:
            break
        if k >= n_max:
            drv.end("failed", "goal_not_reached", f"max_time_s {max_time:g} s ran out", now)
            break
        k += 1
    # let the wheels come to rest (the run commanded zero) so the final pose is where it stops
    sim.set_command(0.0, 0.0, now=now)
    for j in range(1, 26):
        sim.advance_to(now + j * dt)
        events.extend(sim.pop_contacts())
        c, _ = sim.clearance()
        min_clear = min(min_clear, c)
        if sim.wheel_speeds() == (0.0, 0.0):
            break
    o = sim.odometry()
    final_odom = (o["x"], o["y"], o["theta"])
    truth = sim.truth()
    fields = drv.result_fields(final_odom)
    outcome = drv.outcome
    assert outcome is not None
    at_fault = [e for e in events if e["robot_speed_toward_mm_s"] > FAULT_MM_S]
    if events and outcome.state == "succeeded":
        worst = max(events, key=lambda e: e["robot_speed_toward_mm_s"])
        outcome = replace(outcome, state="failed", code="contact",
                          message=f"the goal was reached but the robot touched {worst['with']!r} "
                                  f"({len(events)} contact(s), {len(at_fault)} driving into it)")
    st = drv.stats()
    return OfflineResult(
        driver=drv.name, world=world, known_map=known, start=start, goal=goal, outcome=outcome,  # type: ignore[arg-type]
        reached=bool(fields.pop("reached")), time_s=drv.mission_time(outcome.mono),
        final_error_mm=float(fields.pop("final_error_mm")),
        truth_final_error_mm=math.hypot(truth[0] - goal[0], truth[1] - goal[1]),
        final_pose=final_odom, contacts=len(at_fault), contacts_total=len(events), contact_events=events,
        min_clearance_mm=min_clear, replans=int(st["replans"]), blocked_s=float(st["blocked_s"]),
        replan_latencies_s=[float(v) for v in st["replan_latencies_s"]], perception=bool(st["perception"]),
        path_doc=drv.path_doc, sim_time_s=now, wall_time_s=_time.perf_counter() - wall0,
        extra={k2: v for k2, v in fields.items() if v is not None},
        track=track, odom_track=odom_track, movers=movers, sensed=drv.sensed_obstacles(),
        sensed_seen=list(seen.values()),
    )


def plot_offline(res: OfflineResult, out_png: str, title: str | None = None) -> str:
    """Draw the run: the true obstacles (grey; the ones the robot knew outlined in black), the
    movers' tracks (their disks fading over time), the sensed obstacles (orange, dashed), the
    planned path (thin blue), the true driven path (red), the odometry (dotted), the contacts (x)."""
    import numpy as np
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle as CirclePatch
    from matplotlib.patches import Polygon as PolygonPatch
    from matplotlib.patches import Rectangle

    from nav.world import CircleObstacle

    fig = Figure(figsize=(10.0, 7.0), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    wmap = res.world.map
    known_ids = {ob.id for ob in res.known_map.obstacles}
    b = wmap.bounds
    if b is not None:
        ax.add_patch(Rectangle((b.xmin, b.ymin), b.xmax - b.xmin, b.ymax - b.ymin, fill=False, ec="0.6", lw=0.8,
                               ls="--"))
    for ob in wmap.obstacles:
        known = ob.id in known_ids
        kw = dict(fc="0.55" if known else "0.8", ec="black" if known else "0.5", lw=1.0 if known else 0.6,
                  hatch=None if known else "//", zorder=2)
        if isinstance(ob, CircleObstacle):
            ax.add_patch(CirclePatch(ob.center, ob.radius, **kw))
        else:
            ax.add_patch(PolygonPatch(np.asarray(ob.points), closed=True, **kw))
    cmap = ["tab:purple", "tab:green", "tab:brown", "tab:pink", "tab:olive", "tab:cyan"]
    for i, (mid, tr) in enumerate(res.movers.items()):
        if not tr:
            continue
        col = cmap[i % len(cmap)]
        arr = np.asarray(tr)
        ax.plot(arr[:, 1], arr[:, 2], color=col, lw=0.8, alpha=0.7, zorder=3)
        step = max(1, len(arr) // 12)
        for j in range(0, len(arr), step):
            ax.add_patch(CirclePatch((arr[j, 1], arr[j, 2]), arr[j, 3], fill=False, ec=col,
                                     alpha=0.15 + 0.6 * j / len(arr), lw=0.8, zorder=3))
        ax.add_patch(CirclePatch((arr[-1, 1], arr[-1, 2]), arr[-1, 3], fc=col, alpha=0.5, zorder=3))
        ax.annotate(mid, (arr[-1, 1], arr[-1, 2]), fontsize=7, color=col)
    for o in res.sensed_seen:
        if o.get("kind", "circle") == "circle" and o.get("center") is not None:
            ax.add_patch(CirclePatch(tuple(o["center"]), float(o.get("radius", 20.0)), fill=False, ec="tab:orange",
                                     ls="--", lw=1.0, zorder=4))
    if res.path_doc and res.path_doc.get("polyline"):
        pl = np.asarray(res.path_doc["polyline"], dtype=float)
        ax.plot(pl[:, 0], pl[:, 1], color="tab:blue", lw=1.0, alpha=0.7, zorder=5, label="first plan")
    if res.track:
        tr = np.asarray(res.track)
        ax.plot(tr[:, 1], tr[:, 2], color="tab:red", lw=1.6, zorder=6, label="driven (truth)")
    if res.odom_track:
        od = np.asarray(res.odom_track)
        ax.plot(od[:, 0], od[:, 1], color="tab:red", lw=0.8, ls=":", zorder=6, label="odometry")
    for c in res.contact_events:
        ax.plot(c["robot"]["x"], c["robot"]["y"], "x", color="black", ms=9, mew=2, zorder=8)
    ax.plot(*res.start[:2], "o", color="tab:green", zorder=8, label="start")
    ax.plot(*res.goal, "*", color="gold", mec="black", ms=14, zorder=8, label="goal")
    ax.add_patch(CirclePatch(res.start[:2], KHEPERA_IV.radius_mm, fill=False, ec="tab:green", zorder=8))
    from matplotlib.patches import Patch

    handles, labels = ax.get_legend_handles_labels()
    proxies = [(Patch(fc="0.55", ec="black"), "known obstacle"), (Patch(fc="0.8", ec="0.5", hatch="//"), "unknown obstacle")]
    if res.movers:
        proxies.append((Patch(fc="tab:purple", alpha=0.5), "mover (track, end)"))
    if res.sensed_seen:
        proxies.append((Patch(fill=False, ec="tab:orange", ls="--"), "sensed obstacle"))
    if res.contact_events:
        proxies.append((ax.plot([], [], "x", color="black", ms=9, mew=2)[0], "contact"))
    ax.legend(handles + [p for p, _ in proxies], labels + [t for _, t in proxies], loc="upper left",
              bbox_to_anchor=(1.01, 1.0), fontsize=8)
    ax.set_aspect("equal")
    if b is not None:
        ax.set_xlim(b.xmin - 50, b.xmax + 50)
        ax.set_ylim(b.ymin - 50, b.ymax + 50)
    else:
        ax.autoscale_view()
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    d = res.to_dict()
    ax.set_title(title or (f"{res.world.name}: {res.driver} - {d['state']}"
                           + (f" ({d['error']['code']})" if d["error"] else "")
                           + f", {d['time_s']} s, contacts {res.contacts}/{res.contacts_total}, replans {res.replans}, "
                             f"blocked {d['blocked_s']} s"), fontsize=10)
    fig.savefig(out_png, dpi=110)
    return out_png
