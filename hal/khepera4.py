"""The real Khepera IV: a HAL backend speaking its line protocol (docs/agent-protocol.md).

Two dialects, chosen by the robot URL (:func:`parse_robot_url`):

- ``tcp://HOST:PORT``, ``serial:///dev/ttyUSB0``: our agent ``khepera-agent`` (agent/), protocol
  revision 2 or revision 1, told apart at connection: the backend sends ``Y`` (revision 2's
  hello: revision, the agent's deadman time, the owner); a revision-1 agent answers it with
  its error ``z,unknown_command`` and the backend speaks revision 1 on that link; ``$`` (K-Team's
  stock server) is refused with a message naming the ``kh4server+`` URL. ``?rev=1`` / ``?rev=2``
  skips the detection and insists on that revision. The agent stops the wheels by itself in both
  revisions (deadman 250 ms, connection closed). Revision 2 streams by default (``W``: odometry
  pushed at 100 Hz, IR at 50 Hz, ultrasonic at 10 Hz; ``?stream=0`` polls instead, see
  ``STREAM_DEFAULT`` and docs/agent-protocol.md, "Streaming"). Revision 1 has no streaming and
  no ultrasonic: it is polled every tick (``D``, ``H``, ``E``), :meth:`ultrasonic_reading` stays
  None (perception works on the IR ring alone) and :meth:`ground` None (8 IR values only).
- ``kh4server+tcp://HOST:PORT``, ``kh4server+serial:///dev/ttyUSB0``: K-Team's stock
  ``kh4server`` (libkhepera templates), exactly: the stock letters only, ``$`` errors, **no
  deadman** (a controller that dies leaves the wheels turning): the backend logs a WARNING at
  start and says so in ``info().detail["deadman"]``; the service refuses this dialect over a
  network link unless ``--accept-no-deadman``.

A :class:`hal.polling.PollingBackend`: the base owns the I/O thread, the fixed-rate schedule
(``1 / odom_hz``), the reconnect backoff, the latest-state slot (every sample passes an
:class:`hal.odometry.OdometryGuard`), the ``on_sample`` listener (the service publishes it on
``{prefix}/odom``; this module speaks no Zenoh) and the command timeout rule. This module
implements the link: every tick it sends the command in force (``D``, firmware units), reads
the encoder counters (``R``) and wheel speeds (``E``) (or, streaming, takes the newest ``@o``
line), integrates differential-drive dead reckoning from the encoder deltas and returns the new
:class:`~hal.base.RobotState`; every ``aux_period_s`` it also reads the IR sensors (``N``: 8
ring + 4 ground), the ultrasonic sensors (``G``, cm) and the battery (``V,0``, ``V,5``,
``V,6``). The newest sensor readings carry their stamps (:meth:`proximity_reading`,
:meth:`ultrasonic_reading`).

Calibration (``calibration``): ``{"wheel_distance_mm", "encoder_scale"}`` as written by
``khepera-nav calibrate``: the wheel distance replaces the robot's, every encoder pulse counts
``PULSE_TO_MM * encoder_scale`` mm.

Pose: the robot has no absolute position sensor. Dead reckoning starts from ``initial_pose``
when one is given (then :attr:`pose_known` is True), else from (0, 0, 0) with
:attr:`pose_known` False until :meth:`reset_pose` (or :meth:`set_pose`).

Safety on this side: a command older than ``command_timeout_s`` is replaced by zero speeds;
``close()`` sends ``D,0,0`` first. A ``D`` refused with ``$,not_owner`` (``z,not_owner`` in
revision 1: another connection owns the wheels) is counted in ``refused``.

Failures: a garbled reply is counted (``garbled``, ``agent_errors``) and that sample skipped; a
timeout or a closed link marks the link down and the base reconnects with exponential backoff.
Units: mm, mm/s, rad; ultrasonic ranges reported in mm.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import urllib.parse
from collections.abc import Callable
from pathlib import Path

from hal.base import HalError, RobotDisconnected, RobotState, WheelCommand
from hal.polling import Backoff, PollingBackend
from hal.protocol import (
    IR_RING_COUNT,
    MAX_SPEED_UNITS,
    PROTOCOL_VERSION,
    PULSE_TO_MM,
    REV1_VERSION,
    SPEED_UNIT_MM_S,
    AgentError,
    ProtocolError,
    encode_command,
    encode_set_speed,
    ir_values,
    is_rev1_error,
    mm_s_to_units,
    parse_hello,
    parse_reply,
    parse_stream,
    units_to_mm_s,
    us_values,
    wrap_int32,
)
from hal.transport import Transport, transport_from_url
from nav.clock import SYSTEM_CLOCK, Clock
from nav.kinematics import integrate_pose, wheels_to_unicycle, wrap_angle
from nav.robot import KHEPERA_IV, Robot

__all__ = ["DIALECT_PREFIX", "REVISIONS", "STREAM_DEFAULT", "Khepera4Backend", "RobotUrl", "load_calibration",
           "parse_robot_url"]

log = logging.getLogger(__name__)

DEFAULT_URL = "tcp://127.0.0.1:50007"
#: URL scheme prefix of K-Team's stock server
DIALECT_PREFIX = "kh4server+"
#: streaming mode by default (``?stream=``) with a revision-2 agent: on (issue 11: the controller
#: sends only ``D`` and reads the newest pushed odometry, its tick never blocks on three round
#: trips). Polling sees a command's effect sooner on bare loopback, streaming on any link with a
#: few ms of delay, as Wi-Fi: docs/benchmarks.md, "Robot agent: polled versus streaming".
STREAM_DEFAULT = True
#: agent protocol revisions the backend speaks (``?rev=``; none given: detected at connection)
REVISIONS = (1, 2)
#: streaming periods asked with ``W,1,o,i,u`` (ms): odometry, IR, ultrasonic
STREAM_PERIODS_MS = (10, 20, 100)
#: a stream: without an ``@o`` line for this long, poll ``R``/``E`` instead for that tick (s)
STREAM_FALLBACK_S = 0.1
#: ultrasonic values (cm) that are not a range: 0 = nearer than 25 cm, 1000 = nothing within
#: 250 cm, 2000 = sensor disabled (kb_khepera4.h)
US_NEAR_CM, US_NOTHING_CM, US_DISABLED_CM = 0, 1000, 2000


@dataclasses.dataclass(frozen=True)
class RobotUrl:
    """A parsed robot URL: the dialect, the transport URL, whether it is a network link, and
    the options of its query (``stream``; ``revision``: 1, 2 or None = detect at connection;
    ``stream_given``: whether ``stream`` was in the URL)."""

    dialect: str  # "agent" | "kh4server"
    transport_url: str
    network: bool
    stream: bool
    revision: int | None = None
    stream_given: bool = False


def _flag(value: str, name: str, url: str) -> bool:
    v = value.strip().lower()
    if v in ("1", "true", "yes", "on"):
        return True
    if v in ("0", "false", "no", "off"):
        return False
    raise HalError(f"bad robot URL {url!r}: {name}={value!r} is not 0 or 1")


def parse_robot_url(url: str) -> RobotUrl:
    """``tcp://H:P[?stream=0|1][&rev=1|2]`` / ``serial:///dev/X[?baud=B]`` (our agent: revision
    2, streaming by default, or revision 1, polled; detected unless ``rev`` says) or
    ``kh4server+tcp://H:P`` / ``kh4server+serial:///dev/X`` (K-Team's stock server). Unknown
    query options, and ``rev=1`` with ``stream=1`` (revision 1 has no streaming), are refused
    (``HalError`` naming them)."""
    if not isinstance(url, str) or not url:
        raise HalError(f"bad robot URL {url!r}")
    dialect = "agent"
    rest = url
    if url.startswith(DIALECT_PREFIX):
        dialect, rest = "kh4server", url[len(DIALECT_PREFIX):]
    parsed = urllib.parse.urlsplit(rest)
    if dialect == "kh4server" and parsed.scheme not in ("tcp", "serial"):
        raise HalError(f"bad robot URL {url!r}: use kh4server+tcp://HOST:PORT or kh4server+serial:///dev/DEVICE")
    allowed = {"stream", "rev"} if dialect == "agent" else set()
    if parsed.scheme == "serial":
        allowed |= {"baud", "baudrate"}
    stream = STREAM_DEFAULT if dialect == "agent" else False
    stream_given = False
    revision = None
    keep = []
    if parsed.scheme in ("tcp", "serial"):
        try:
            pairs = urllib.parse.parse_qsl(parsed.query, keep_blank_values=True, strict_parsing=bool(parsed.query))
        except ValueError as exc:
            raise HalError(f"bad robot URL {url!r}: {exc}") from exc
        unknown = sorted({k for k, _ in pairs} - allowed)
        if unknown:
            raise HalError(f"bad robot URL {url!r}: unknown option(s) {', '.join(unknown)} "
                           f"(allowed: {', '.join(sorted(allowed)) or 'none'})")
        for k, v in pairs:
            if k == "stream":
                stream, stream_given = _flag(v, k, url), True
            elif k == "rev":
                if v.strip() not in ("1", "2"):
                    raise HalError(f"bad robot URL {url!r}: rev={v!r} is not 1 or 2 (the agent's protocol revision)")
                revision = int(v)
            else:
                keep.append((k, v))
        if revision == 1:
            if stream and stream_given:
                raise HalError(f"bad robot URL {url!r}: revision 1 has no streaming mode (drop stream=1, or use rev=2)")
            stream = False
        rest = urllib.parse.urlunsplit(parsed._replace(query=urllib.parse.urlencode(keep)))
    network = parsed.scheme in ("tcp", "socket", "rfc2217")
    return RobotUrl(dialect=dialect, transport_url=rest, network=network, stream=stream, revision=revision,
                    stream_given=stream_given)


def load_calibration(path: str | Path) -> dict:
    """A calibration file of ``khepera-nav calibrate``: ``{"wheel_distance_mm": mm,
    "encoder_scale": factor, ...}``. Raises :class:`HalError` naming the problem."""
    try:
        doc = json.loads(Path(path).read_text())
    except OSError as exc:
        raise HalError(f"calibration file {path}: {exc.strerror or exc}") from exc
    except ValueError as exc:
        raise HalError(f"calibration file {path}: not JSON ({exc})") from exc
    if not isinstance(doc, dict):
        raise HalError(f"calibration file {path}: expected an object")
    out = {}
    for key, lo, hi in (("wheel_distance_mm", 50.0, 200.0), ("encoder_scale", 0.5, 2.0)):
        v = doc.get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
            raise HalError(f"calibration file {path}: {key} must be a number in [{lo}, {hi}], got {v!r}")
        out[key] = float(v)
    return out


class Khepera4Backend(PollingBackend):
    """The Khepera IV through our agent (revision 2 or 1) or K-Team's stock kh4server.

    transport: a robot URL (see :func:`parse_robot_url`) or a :class:`~hal.transport.Transport`
    (then ``dialect`` says which protocol it carries, ``network`` whether it is a network link).
    robot: geometry (wheel distance 105.4 mm) and wheel speed limit.
    odom_hz: poll rate of encoders/speeds and rate of the odometry samples (default 50 Hz).
    timeout_s: bound on connecting and on every request/reply (default 0.2 s).
    reconnect: retry after a lost link, waiting ``backoff_initial_s`` doubling up to
    ``backoff_max_s`` between attempts.
    command_timeout_s: a command older than this is replaced by zero speeds (``None``: never).
    max_consecutive_errors: this many garbled replies in a row are treated as a lost link.
    initial_pose: (x, y, theta) the odometry starts from, in mm, mm, rad; ``None`` (default):
    from (0, 0, 0), with :attr:`pose_known` False until :meth:`reset_pose` is called.
    poll_speeds: also read ``E`` every tick (measured wheel speeds); else speeds come from the
    encoder deltas.
    aux_period_s: period of the slower ``N`` (IR), ``G`` (ultrasonic) and ``V`` (battery) reads;
    ``None`` off.
    stream: agent dialect only: use revision 2's streaming mode (``None``: the URL's ``stream``
    option, else ``STREAM_DEFAULT``); a revision-1 agent is polled whatever this says.
    revision: agent dialect only: 1 or 2 to insist on that protocol revision, ``None`` (default,
    or the URL's ``rev``) to detect it at every connection.
    calibration: a dict (``wheel_distance_mm``, ``encoder_scale``) or the path of a calibration
    file (:func:`load_calibration`).
    on_sample, stale_s, wait_for_link, clock, threaded, odometry_limits: see
    :class:`hal.polling.PollingBackend`.
    """

    name = "khepera4"

    def __init__(
        self,
        transport: Transport | str = DEFAULT_URL,
        *,
        robot: Robot = KHEPERA_IV,
        odom_hz: float = 50.0,
        timeout_s: float = 0.2,
        reconnect: bool = True,
        backoff_initial_s: float = 0.1,
        backoff_max_s: float = 2.0,
        command_timeout_s: float | None = 0.5,
        max_consecutive_errors: int = 10,
        initial_pose: tuple[float, float, float] | None = None,
        poll_speeds: bool = True,
        aux_period_s: float | None = 0.5,
        dialect: str | None = None,
        network: bool | None = None,
        stream: bool | None = None,
        revision: int | None = None,
        calibration: dict | str | Path | None = None,
        on_sample: Callable[[RobotState], None] | None = None,
        stale_s: float = 0.5,
        wait_for_link: bool = False,
        clock: Clock = SYSTEM_CLOCK,
        threaded: bool = True,
        odometry_limits=None,
    ) -> None:
        if not (odom_hz > 0 and math.isfinite(odom_hz)):
            raise HalError(f"odom_hz must be a positive number, got {odom_hz!r}")
        if not (timeout_s > 0 and math.isfinite(timeout_s)):
            raise HalError(f"timeout_s must be a positive number, got {timeout_s!r}")
        stream_given = stream is not None
        if isinstance(transport, str):
            url = parse_robot_url(transport)
            if dialect is not None and dialect != url.dialect:
                raise HalError(f"dialect {dialect!r} contradicts the robot URL {transport!r}")
            dialect = url.dialect
            network = url.network if network is None else network
            stream_given = stream_given or url.stream_given
            stream = url.stream if stream is None else stream
            revision = url.revision if revision is None else revision
            transport = transport_from_url(url.transport_url, timeout_s=timeout_s)
        elif not isinstance(transport, Transport):
            raise HalError(f"transport must be a Transport or a URL, got {type(transport).__name__}")
        dialect = dialect or "agent"
        if dialect not in ("agent", "kh4server"):
            raise HalError(f"dialect must be 'agent' or 'kh4server', got {dialect!r}")
        if revision is not None and (dialect != "agent" or revision not in REVISIONS):
            raise HalError(f"revision must be 1 or 2 (our agent's protocol), got {revision!r} for dialect {dialect!r}")
        if stream is None:
            stream = STREAM_DEFAULT and dialect == "agent" and revision != 1
        if stream and dialect != "agent":
            raise HalError("the stock kh4server has no streaming mode (stream=1 needs our agent)")
        if stream and revision == 1:
            raise HalError("revision 1 has no streaming mode (stream=1 needs a revision-2 agent)")
        if initial_pose is not None:
            pose = tuple(float(v) for v in initial_pose)
            if len(pose) != 3 or not all(math.isfinite(v) for v in pose):
                raise HalError("initial_pose must be three finite numbers (x mm, y mm, theta rad), "
                               f"got {initial_pose!r}")
        else:
            pose = (0.0, 0.0, 0.0)
        if isinstance(calibration, (str, Path)):
            calibration = load_calibration(calibration)
        calibration = dict(calibration or {})
        if "wheel_distance_mm" in calibration:
            robot = dataclasses.replace(robot, wheel_distance_mm=float(calibration["wheel_distance_mm"]))
        self.encoder_scale = float(calibration.get("encoder_scale", 1.0))
        if not (0.5 <= self.encoder_scale <= 2.0):
            raise HalError(f"encoder_scale must be in [0.5, 2.0], got {self.encoder_scale!r}")
        self.calibration = calibration or None
        if odometry_limits is None:
            from hal.odometry import OdometryLimits

            # a polled link's reply latency varies (a loaded host, Wi-Fi): the encoders were read
            # up to a few tens of ms away from their stamp, hence the wider jump slack
            odometry_limits = OdometryLimits(max_wheel_speed_mm_s=robot.max_wheel_speed_mm_s, jump_slack_mm=60.0)
        super().__init__(
            period_s=1.0 / float(odom_hz), clock=clock, stale_s=stale_s, reconnect=reconnect,
            backoff=Backoff(backoff_initial_s, backoff_max_s), command_timeout_s=command_timeout_s,
            max_consecutive_errors=max_consecutive_errors, wait_for_link=wait_for_link, on_sample=on_sample,
            odometry_limits=odometry_limits, threaded=threaded, thread_name="khepera4-io")
        self._transport = transport
        self.dialect = dialect
        self.network = bool(network) if network is not None else False
        #: streaming asked (revision 2 only); :attr:`streaming` says whether the link streams
        self.stream = bool(stream)
        self._stream_given = stream_given
        #: the revision insisted on (None: detected at every connection)
        self.revision = revision
        #: the dialect on the wire once connected: "agent" (revision 2), "rev1", "kh4server"
        self._wire = "kh4server" if dialect == "kh4server" else "agent" if revision != 1 else "rev1"
        self._streaming = False
        self._rev1_noted = False
        self.robot = robot
        self.timeout_s = float(timeout_s)
        self.backoff_initial_s = self.backoff.initial_s
        self.backoff_max_s = self.backoff.max_s
        self.poll_speeds = bool(poll_speeds)
        self.aux_period_s = aux_period_s
        # whole units within the robot's wheel speed limit (1000 mm/s -> 1474 units)
        self._speed_limit_units = min(MAX_SPEED_UNITS,
                                      int(math.floor(robot.max_wheel_speed_mm_s / SPEED_UNIT_MM_S + 1e-9)))
        self._last_sent: tuple[int, int] | None = None
        # odometry (written under _lock: by the I/O thread, and by reset_pose)
        self._pose_known = initial_pose is not None
        self._x, self._y, self._theta = pose
        self._enc: tuple[int, int] | None = None
        self._enc_time = 0.0
        # sensor readings: (values, wall-clock stamp s)
        self._ir: tuple[tuple[int, ...], float] | None = None
        self._us: tuple[tuple[float | None, ...], float] | None = None
        self._battery: dict | None = None
        self._version: dict | None = None
        self._next_aux = 0.0
        # streaming: the newest @o not yet used ((el, er, sl, sr), monotonic), and when one came
        self._stream_odo: tuple[tuple[int, ...], float, float] | None = None
        self._stream_seen = 0.0
        self._stats.update({"garbled": 0, "agent_errors": 0, "rebaselines": 0, "refused": 0, "stream_lines": 0,
                            "stream_fallbacks": 0})
        if self.dialect == "kh4server":
            log.warning("khepera4: K-Team's stock kh4server at %s has NO DEADMAN: if this controller dies or "
                        "its link drops, the wheels keep the last speed until someone sends D,0,0. Keep the "
                        "robot in reach and its power switch at hand.", transport.describe())

    @property
    def has_deadman(self) -> bool:
        """Whether the robot side stops the wheels by itself when this controller goes silent."""
        return self.dialect == "agent"

    # -- the link (PollingBackend hooks) ------------------------------------------------------
    def describe_link(self) -> str:
        prefix = DIALECT_PREFIX if self.dialect == "kh4server" else ""
        return prefix + self._transport.describe()

    def open_link(self) -> None:
        """Open the transport; agent: ``Y`` (hello, revision 2; a revision-1 agent answers
        ``z,...``), then ``W`` when streaming; every dialect: ``B`` (firmware revision)."""
        t = self._transport
        t.stream_sink = self._on_stream_line if self.stream else None
        wire = self._wire
        try:
            t.open()
            version: dict = {"dialect": self.dialect}
            if self.dialect == "agent" and self.revision != 1:
                hello = t.request(encode_command("Y"))
                wire = "rev1" if is_rev1_error(hello) else "agent"
                if wire == "rev1" and self.revision == 2:
                    raise RobotDisconnected(
                        f"the robot answers Y (hello) with {hello.strip()[:32]!r}: a revision-1 agent, and rev=2 "
                        "was asked; drop rev=2 (or use rev=1), or update the agent (docs/real-robot.md)")
            if wire == "rev1":
                version.update(self._open_rev1(t))
            elif self.dialect == "agent":
                try:
                    revision, deadman_ms, owner = parse_hello(hello)
                except AgentError as exc:
                    raise RobotDisconnected(
                        f"the robot answers '$' to Y (hello): it is not our agent (K-Team's stock kh4server?); "
                        f"use {DIALECT_PREFIX}{t.describe()} for the stock server") from exc
                if revision != PROTOCOL_VERSION:
                    raise RobotDisconnected(f"the agent speaks protocol revision {revision}, this backend "
                                            f"{PROTOCOL_VERSION}: update the agent (agent/, docs/real-robot.md)")
                version.update(protocol=revision, deadman_ms=deadman_ms, owner_at_connect=owner)
                if deadman_ms > 500:
                    log.warning("khepera4: the agent's deadman is %d ms (250 ms recommended): the robot may run "
                                "that long after its controller is gone", deadman_ms)
                if owner == -1:
                    log.warning("khepera4: another connection owns the wheels at %s: our commands are refused until "
                                "it stops for %d ms", t.describe(), deadman_ms)
                if self.stream:
                    periods = parse_reply(t.request(encode_command("W", 1, *STREAM_PERIODS_MS)), "w")
                    version["stream_ms"] = list(periods)
            if wire != "rev1":
                (version["firmware"],) = parse_reply(t.request(encode_command("B")), "b")
        except HalError:
            t.close()
            raise
        firmware = version["firmware"]
        if firmware is not None:
            version["firmware_version"] = chr(ord("A") + ((firmware >> 4) & 0x0F))
            version["firmware_revision"] = firmware & 0x0F
        streaming = self.stream and wire == "agent"
        if wire == "rev1" and not self._rev1_noted:
            self._rev1_noted = True
            log.log(logging.WARNING if self._stream_given and self.stream else logging.INFO,
                    "khepera4: %s speaks protocol revision 1: polled every tick (no streaming), no ultrasonic "
                    "and no ground sensors (perception on the 8 IR ring sensors alone)", t.describe())
        if not streaming:
            t.stream_sink = None
        with self._lock:
            self._wire = wire
            self._streaming = streaming
            self._version = version
            self._last_sent = None
            self._stream_odo = None
            self._stream_seen = self.clock.monotonic()
        self._next_aux = self.clock.monotonic()

    def _open_rev1(self, t: Transport) -> dict:
        """Revision 1 at connection: ``B`` -> ``b,1,firmware`` (no hello, the deadman is the
        agent's ``--deadman-ms``, 250 ms by default, not reported)."""
        line = t.request(encode_command("B", dialect="rev1"))
        try:
            protocol, firmware = parse_reply(line, "b", "rev1")
        except ProtocolError as exc:
            raise RobotDisconnected(
                f"the robot answers B with {line.strip()[:32]!r}, not revision 1's b,1,<firmware>: drop rev=1 "
                f"(revision 2), or use {DIALECT_PREFIX}{t.describe()} for K-Team's stock server") from exc
        if protocol != REV1_VERSION:
            raise RobotDisconnected(f"the agent announces protocol revision {protocol} in its B reply, "
                                    f"expected {REV1_VERSION} (rev=1)")
        return {"protocol": REV1_VERSION, "deadman_ms": None, "owner_at_connect": None,
                "firmware": firmware if 0 <= firmware <= 0xFF else None}

    @property
    def protocol_revision(self) -> int | None:
        """The agent's protocol revision on the current (or last) link: 2, 1, or None (not
        connected yet, or the stock server)."""
        with self._lock:
            version = self._version
        return version.get("protocol") if version else None

    @property
    def streaming(self) -> bool:
        """Whether the current link streams (revision 2 with ``stream``)."""
        with self._lock:
            return self._streaming

    def close_link(self, final: bool) -> None:
        if final and self._transport.is_open:
            try:
                parse_reply(self._transport.request(encode_set_speed(0, 0)), "d", self._wire)
            except HalError as exc:
                self._note_error(f"final stop: {exc}")
        self._transport.close()

    def write_command(self, command: WheelCommand) -> None:
        """``D`` with the command in firmware units, clamped to the robot's limit; a
        ``$,not_owner`` (``z,not_owner``) refusal is counted (``refused``), nothing moved."""
        lim = self._speed_limit_units
        units = (max(-lim, min(lim, mm_s_to_units(command.vl))), max(-lim, min(lim, mm_s_to_units(command.vr))))
        try:
            parse_reply(self._transport.request(encode_set_speed(*units)), "d", self._wire)
        except AgentError as exc:
            if exc.reason != "not_owner":
                raise
            # another connection owns the wheels: our command was refused (nothing moved)
            with self._lock:
                self._stats["refused"] += 1
                self._last_error = "command refused: another controller owns the wheels (not_owner)"
        else:
            with self._lock:
                self._last_sent = units

    def poll(self, now: float) -> RobotState | None:
        t = self._transport
        state = None
        if self._streaming and self._enc is not None:  # the first counters are polled: the baseline
            t.collect()
            with self._lock:
                got, self._stream_odo = self._stream_odo, None
                seen = self._stream_seen
            if got is not None:
                (el, er, sl, sr), t_enc, w_enc = got
                state = self._integrate(el, er, t_enc, (units_to_mm_s(sl) * self.encoder_scale,
                                                       units_to_mm_s(sr) * self.encoder_scale), w_enc)
            elif now - seen > STREAM_FALLBACK_S:
                with self._lock:
                    self._stats["stream_fallbacks"] += 1
                state = self._poll_encoders(t)
        else:
            state = self._poll_encoders(t)
        if self.aux_period_s is not None and now >= self._next_aux:
            self._next_aux = now + self.aux_period_s
            self._aux(t)
        return state

    def _poll_encoders(self, t: Transport) -> RobotState:
        wire = self._wire
        enc = "H" if wire == "rev1" else "R"  # revision 1 reads the encoders with H
        left, right = parse_reply(t.request(encode_command(enc, dialect=wire)), enc, wire)
        t_enc, w_enc = self.clock.monotonic(), self.clock.time()  # the sample's time: its encoder read
        speeds = None
        if self.poll_speeds:
            el, er = parse_reply(t.request(encode_command("E", dialect=wire)), "e", wire)
            speeds = (units_to_mm_s(el) * self.encoder_scale, units_to_mm_s(er) * self.encoder_scale)
        return self._integrate(left, right, t_enc, speeds, w_enc)

    def _on_stream_line(self, line: bytes) -> None:
        """A ``@`` line from the agent (I/O thread, inside a transport call); never raises."""
        try:
            kind, _t_ms, values = parse_stream(line)
        except ProtocolError:
            with self._lock:
                self._stats["garbled"] += 1
            return
        mono, wall = self.clock.monotonic(), self.clock.time()
        with self._lock:
            self._stats["stream_lines"] += 1
            if kind == "o":
                self._stream_odo = (values, mono, wall)
                self._stream_seen = mono
            elif kind == "n":
                self._ir = (ir_values(values), wall)
            elif kind == "g":
                self._us = (self._us_mm(values), wall)

    def on_bad_reply(self, exc: HalError) -> None:
        with self._lock:
            self._stats["agent_errors" if isinstance(exc, AgentError) else "garbled"] += 1

    def extra_detail(self) -> dict:
        cmd_units = self._last_sent
        ir = self._ir
        us = self._us
        return {
            "dialect": self.dialect,
            "deadman": self.has_deadman,
            "warning": None if self.has_deadman else
            "K-Team's stock kh4server has no deadman: the wheels keep turning if this controller dies",
            "streaming": self._streaming,
            "sent_units": list(cmd_units) if cmd_units is not None else None,
            "agent": dict(self._version) if self._version else None,
            "battery": dict(self._battery) if self._battery else None,
            "proximity": list(ir[0][:8]) if ir is not None else None,
            "ground": list(ir[0][8:]) if ir is not None and len(ir[0]) > IR_RING_COUNT else None,
            "ultrasonic_mm": list(us[0]) if us is not None else None,
            "calibration": dict(self.calibration) if self.calibration else None,
            "pose_known": self._pose_known,
        }

    # -- abilities (hal.abilities) --------------------------------------------------------------
    def proximity(self) -> tuple[int, ...] | None:
        """The newest IR ring reading (8 values, 0..1023), or None."""
        with self._lock:
            return self._ir[0][:8] if self._ir is not None else None

    def proximity_reading(self) -> tuple[tuple[int, ...], float] | None:
        """(the 8 ring values, wall-clock stamp in s) of the newest IR reading, or None."""
        with self._lock:
            return (self._ir[0][:8], self._ir[1]) if self._ir is not None else None

    def ground(self) -> tuple[int, ...] | None:
        """The newest ground IR reading (4 values, 0..1023), or None (also with revision 1,
        which reads the ring only)."""
        with self._lock:
            ir = self._ir
        return ir[0][8:] if ir is not None and len(ir[0]) > IR_RING_COUNT else None

    def ultrasonic_reading(self) -> tuple[tuple[float | None, ...], float] | None:
        """(5 ranges in mm, None where nothing is in range, wall-clock stamp in s) of the newest
        ultrasonic reading (left 90, left 45, front, right 45, right 90 degrees), or None (always
        with a revision-1 agent: revision 1 has no ultrasonic command)."""
        with self._lock:
            return self._us

    def battery(self) -> dict | None:
        """The newest battery reading ``{"voltage_mv", "percent", "charging"}``, or None."""
        with self._lock:
            return dict(self._battery) if self._battery else None

    @property
    def pose_known(self) -> bool:
        """True once the odometry is anchored to the robot's real pose (``initial_pose`` given,
        or :meth:`reset_pose` called). Dead reckoning from an unknown start is not a pose."""
        with self._lock:
            return self._pose_known

    def reset_pose(self, x: float = 0.0, y: float = 0.0, theta: float = 0.0) -> tuple[float, float, float]:
        """Restart dead reckoning from (x, y, theta) (mm, mm, rad) at once: :meth:`read` returns
        the new pose right away (a new sample, next ``seq``, same reception time), the next
        encoder deltas are integrated from it, the odometry guard starts a new track, and
        :attr:`pose_known` turns True. Works while the link is down too. Returns the pose set
        (theta wrapped to [-pi, pi))."""
        pose = (float(x), float(y), float(theta))
        if not all(math.isfinite(v) for v in pose):
            raise HalError(f"pose must be finite numbers, got {(x, y, theta)!r}")
        x, y, theta = pose[0], pose[1], wrap_angle(pose[2])
        accepted = False
        with self._lock:
            self._x, self._y, self._theta = x, y, theta
            self._pose_known = True
            self.guard.reset()
            state = self._state
            if state is not None:
                state = dataclasses.replace(state, x=x, y=y, theta=theta, seq=self._next_seq(),
                                            stamp=self.clock.time())
                accepted = self._store_locked(state)
        if accepted:
            self._notify(state)
        return x, y, theta

    def set_pose(self, x: float, y: float, theta: float = 0.0) -> tuple[float, float, float]:
        """:meth:`reset_pose` (the :class:`hal.abilities.SetsPose` ability)."""
        return self.reset_pose(x, y, theta)

    # -- reading the robot ------------------------------------------------------------------------
    @staticmethod
    def _us_mm(values) -> tuple[float | None, ...]:
        """Ultrasonic cm to mm; 0 (nearer than 25 cm) is 250 mm, 1000 / 2000 (nothing, off) None."""
        out: list[float | None] = []
        for cm in us_values(values):
            if cm in (US_NOTHING_CM, US_DISABLED_CM) or cm > 250:
                out.append(None)
            else:
                out.append(250.0 if cm == US_NEAR_CM else cm * 10.0)
        return tuple(out)

    def _aux(self, t: Transport) -> None:
        if self._wire == "rev1":
            self._aux_rev1(t)
            return
        if not self._streaming:
            try:
                ir = ir_values(parse_reply(t.request(encode_command("N")), "n"))
                with self._lock:
                    self._ir = (ir, self.clock.time())
            except AgentError:
                pass  # no IR support
            try:
                us = self._us_mm(parse_reply(t.request(encode_command("G")), "g"))
                with self._lock:
                    self._us = (us, self.clock.time())
            except AgentError:
                pass
        battery = {}
        for key, k in (("voltage_mv", 0), ("percent", 5), ("charging", 6)):
            try:
                (value,) = parse_reply(t.request(encode_command("V", k)), "v")
            except AgentError:
                continue
            battery[key] = bool(value) if key == "charging" else value
        if battery:
            with self._lock:
                self._battery = battery

    def _aux_rev1(self, t: Transport) -> None:
        """Revision 1: ``N`` (8 ring values) and ``V`` (``v,mV,percent,charging``); no ultrasonic."""
        try:
            ring = parse_reply(t.request(encode_command("N", dialect="rev1")), "n", "rev1")
            with self._lock:
                self._ir = (ir_values(ring, IR_RING_COUNT), self.clock.time())
        except AgentError:
            pass
        try:
            mv, percent, charging = parse_reply(t.request(encode_command("V", dialect="rev1")), "v", "rev1")
        except AgentError:
            return
        with self._lock:
            self._battery = {"voltage_mv": mv, "percent": percent, "charging": bool(charging)}

    def _integrate(self, left: int, right: int, t_enc: float, speeds: tuple[float, float] | None,
                   w_enc: float | None = None) -> RobotState:
        """Dead reckoning from new encoder counters read at ``t_enc`` (monotonic) / ``w_enc``
        (wall clock: the sample's stamp)."""
        prev, prev_t = self._enc, self._enc_time
        self._enc, self._enc_time = (left, right), t_enc
        dl = dr = 0.0
        dt = t_enc - prev_t if prev is not None else 0.0
        if prev is not None:
            mm = PULSE_TO_MM * self.encoder_scale
            dl = wrap_int32(left - prev[0]) * mm
            dr = wrap_int32(right - prev[1]) * mm
            # a jump no wheel could make in dt (counters reset, agent restarted, misread):
            # start again from the new counters instead of teleporting the pose. Across a
            # reconnect the agent's deadman has stopped the wheels, hence the 0.5 s cap.
            span = min(max(dt, self.period_s), 0.5)
            bound = 2.0 * self.robot.max_wheel_speed_mm_s * span + 5.0
            if abs(dl) > bound or abs(dr) > bound:
                with self._lock:
                    self._stats["rebaselines"] += 1
                    self._last_error = f"encoder jump ({dl:.1f}, {dr:.1f}) mm in {dt:.3f} s ignored"
                dl = dr = 0.0
        if speeds is not None:
            vl, vr = speeds
        elif dt > 0:
            vl, vr = dl / dt, dr / dt
        else:
            vl = vr = 0.0
        v, w = wheels_to_unicycle(vl, vr, self.robot.wheel_distance_mm)
        with self._lock:  # the pose may have been reset meanwhile: integrate from the newest
            if dl or dr:
                x, y, th = integrate_pose(self._x, self._y, self._theta, dl, dr, self.robot.wheel_distance_mm, 1.0)
                self._x, self._y, self._theta = x, y, wrap_angle(th)
            return RobotState(x=self._x, y=self._y, theta=self._theta, v=v, w=w, vl=vl, vr=vr,
                              seq=self._next_seq(), stamp=self.clock.time() if w_enc is None else w_enc,
                              monotonic=t_enc)
