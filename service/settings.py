"""The service's settings: one pydantic-settings class, filled from ``KHEPERA_*`` environment
variables and overridden by command-line flags (a flag wins over the environment).

Every flag of docs/contract.md ("Processes") is here: ``--host``, ``--port``, ``--hal``, ``--db``,
``--control-hz``, ``--listen``/``--connect`` (repeatable), ``--prefix``, ``--zenoh-config``; plus
the service's own (``--robot-url``, ``--stale-ms``, limits, ...). The environment variable of a
field is ``KHEPERA_`` + its name in capitals (``KHEPERA_PORT=8001``, ``KHEPERA_CONTROL_HZ=100``);
list fields take JSON (``'["tcp/127.0.0.1:7447"]'``) or a comma-separated string.

Zenoh endpoints: without ``--zenoh-config``, the service listens on ``tcp/127.0.0.1:7448`` unless
``--listen`` is given and connects to ``tcp/127.0.0.1:7447`` unless ``--connect`` is given; with
a config file, only the endpoints given as flags are added to the file's. Units: mm, mm/s, ms, Hz.
"""

from __future__ import annotations

import argparse
import math
import os
import re
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

__all__ = ["DEFAULT_CONNECT", "DEFAULT_LISTEN", "Settings", "build_parser", "default_db_path", "parse_settings"]

DEFAULT_LISTEN = "tcp/127.0.0.1:7448"
DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
DEFAULT_ROBOT_URL = "tcp://127.0.0.1:50007"
_CONTROLLER_ID_RE = re.compile(r"[A-Za-z0-9._:@/+-]{1,64}")


def default_controller_id() -> str:
    """``service-<hostname>-<pid>``: this service's id in its wheel commands."""
    import socket

    host = re.sub(r"[^A-Za-z0-9.-]", "-", socket.gethostname())[:40] or "host"
    return f"service-{host}-{os.getpid()}"


def default_db_path() -> str:
    """``$XDG_DATA_HOME/khepera-nav/khepera.db`` (``~/.local/share/...`` when unset)."""
    base = os.environ.get("XDG_DATA_HOME") or os.path.join(os.path.expanduser("~"), ".local", "share")
    return os.path.join(base, "khepera-nav", "khepera.db")


def _split_list(value: Any) -> Any:
    """A comma-separated string or a JSON list (from the environment) -> list of str."""
    if value is None:
        return None
    if isinstance(value, str):
        text = value.strip()
        if text.startswith("["):
            from nav import jsonio

            try:
                return jsonio.loads(text)
            except ValueError:
                raise ValueError(f"not a JSON list: {value!r}") from None
        return [p.strip() for p in text.split(",") if p.strip()]
    return value


Endpoints = Annotated[list[str] | None, NoDecode]


def _pose_number(text: str) -> float:
    """A float, or a multiple / fraction of pi (``pi``, ``-pi/2``, ``0.5pi``, ``3*pi/4``): headings
    are easier to type so."""
    t = text.strip().lower()
    m = re.fullmatch(r"([+-]?)(\d*\.?\d*)\*?pi(?:/(\d*\.?\d+))?", t)
    if m:
        sign, factor, divisor = m.groups()
        value = (float(factor) if factor else 1.0) * math.pi / (float(divisor) if divisor else 1.0)
        return -value if sign == "-" else value
    return float(t)

#: the characters of an RFC 6750 bearer token (b64token)
_TOKEN_RE = re.compile(r"[A-Za-z0-9\-._~+/]+=*")


class Settings(BaseSettings):
    """Everything the service can be told (see the module docstring for the layering)."""

    model_config = SettingsConfigDict(env_prefix="KHEPERA_", extra="ignore", validate_default=True)

    # -- HTTP ----------------------------------------------------------------------------
    host: str = Field("127.0.0.1", description="address the REST API binds to")
    port: int = Field(8000, ge=0, le=65535, description="REST port (0: any free port)")
    api_token: str | None = Field(
        None, repr=False,
        description="when set, requests that change state need 'Authorization: Bearer TOKEN' (reads stay open)",
    )
    log_level: Literal["critical", "error", "warning", "info", "debug"] = "warning"

    # -- robot / HAL -----------------------------------------------------------------------
    hal: Literal["sim", "khepera4"] = Field("sim", description="HAL backend")
    robot_url: str = Field(
        DEFAULT_ROBOT_URL, description="khepera4: the robot's URL: our agent (tcp://HOST:PORT[?stream=0][&rev=1|2], "
        "serial:///dev/DEVICE; revision 2 streams by default, revision 1 is detected and polled) or K-Team's stock "
        "server (kh4server+tcp://HOST:PORT, kh4server+serial:///dev/DEVICE)")
    accept_no_deadman: bool = Field(
        False, description="khepera4: drive K-Team's stock kh4server over a network link (kh4server+tcp://) although "
        "it has no deadman: if the service dies or the link drops, the wheels keep turning")
    calibration: str | None = Field(
        None, description="khepera4: calibration file of 'khepera-nav calibrate' (wheel distance, encoder scale)")
    initial_pose: Annotated[tuple[float, float, float] | None, NoDecode] = Field(
        None, description="khepera4: the robot's pose at start, where dead reckoning starts from (mm, mm, rad); "
        "without it (and until POST /robot/pose) missions are refused with pose_unknown",
    )
    stale_ms: float = Field(300.0, gt=0, le=10_000, description="odometry older than this means the robot is lost")
    controller_id: str = Field(
        default_factory=default_controller_id,
        description="this service's id in its wheel commands (the robot obeys one controller at a time)",
    )

    # -- persistence -----------------------------------------------------------------------
    db: str = Field(default_factory=default_db_path, description="SQLite database file")

    # -- recording (docs/recording.md) ---------------------------------------------------
    record: bool = Field(True, description="record every mission to an MCAP file in recording_dir")
    recording_dir: str | None = Field(
        None, description="directory of the mission recordings (default: 'recordings' next to the database)")
    recording_keep: int = Field(100, ge=1, le=100_000, description="keep the newest N recordings")
    recording_max_mb: float = Field(1000.0, gt=0, description="... and at most this many MB of them")
    foxglove_port: int | None = Field(
        None, ge=0, le=65535, description="serve the recording channels live (Foxglove WebSocket) on this port")
    foxglove_host: str = Field("127.0.0.1", description="address the Foxglove WebSocket server binds to")

    # -- control ---------------------------------------------------------------------------
    control_hz: float = Field(50.0, gt=0, le=200, description="control loop rate (max 200 Hz)")
    controller: Literal["smc", "kanayama"] = "smc"
    default_speed_mm_s: float = Field(200.0, gt=0, description="cruise speed of a mission that does not say")
    max_speed_mm_s: float = Field(800.0, gt=0, le=1000, description="largest cruise speed a mission may ask for")
    accel_mm_s2: float = Field(300.0, gt=0, le=1000, description="reference acceleration limit")
    default_tolerance_mm: float = Field(20.0, gt=0)
    default_margin_mm: float = Field(10.0, ge=0, le=500, description="planning margin added to the robot radius")
    latency_compensation: bool = Field(
        True, description="predict the odometry pose forward by its age before computing the command"
    )
    normalise_gains: bool = Field(
        True, description="scale the SMC's k0 to the mission's cruise speed (see nav.mission.mission_controller)"
    )
    diverge_mm: float = Field(150.0, gt=0, description="lateral error that fails a mission (tracking_diverged)")
    goal_timeout_s: float = Field(
        20.0, gt=0, description="time allowed after the reference has ended to settle at the goal"
    )
    trace_hz: float = Field(10.0, gt=0, le=200, description="rate of the stored mission trace")
    rt_priority: int = Field(
        10, ge=0, le=99, description="SCHED_FIFO priority of the control thread when permitted (0: off)"
    )
    loop_gc: bool = Field(
        True, description="collect Python's garbage from the control thread between ticks (automatic GC off; "
        "full collections only while idle) instead of at arbitrary moments that delay ticks",
    )
    switch_interval_ms: float = Field(
        0.5, gt=0, le=100, description="Python thread switch interval (the control thread's GIL latency)"
    )
    state_hz: float = Field(5.0, ge=2, le=50, description="rate of mission/state publications while running")
    replan_in: Literal["process", "thread", "tick"] = Field(
        "process", description="where replannings around sensed obstacles run: a worker process (default: "
        "off the control tick, no GIL shared with it), a thread of the service, or in the control tick")
    replan_budget_ms: float | None = Field(
        None, gt=0, le=1000, description="time budget of one replanning (ms); default 40 off the control tick "
        "(process, thread: the tick goes on meanwhile), 12 in the tick (it must fit in a 20 ms period)")

    # -- map limits ------------------------------------------------------------------------
    # what the planners answer within 2 s and 300 MB on a 2-core machine (bench/bench_limits.py,
    # docs/benchmarks.md): issue 9 lowered them from 5000 obstacles and 100 000 points
    max_obstacles: int = Field(2000, gt=0)
    max_points_per_polygon: int = Field(1000, ge=3)
    max_total_points: int = Field(20_000, ge=3)
    max_abs_coordinate_mm: float = Field(1e7, gt=0)
    max_request_bytes: int = Field(16 * 1024 * 1024, gt=0, description="largest accepted request body")
    plan_timeout_s: float = Field(
        1.0, gt=0, le=600, description="wall time one planning may take; past it the path is no_path / too_complex",
    )
    plan_memory_mb: float = Field(
        150.0, gt=0, le=100_000,
        description="working memory (MiB) one planning may build; past it the path is no_path / too_complex",
    )

    # -- zenoh -----------------------------------------------------------------------------
    listen: Endpoints = Field(None, description=f"Zenoh listen endpoints (default {DEFAULT_LISTEN})")
    connect: Endpoints = Field(None, description=f"Zenoh connect endpoints (default {DEFAULT_CONNECT})")
    prefix: str = Field("khepera", description="key expression prefix")
    zenoh_config: str | None = Field(None, description="Zenoh JSON5 config file")
    tls: str | None = Field(
        None, description="directory of 'khepera-nav tls init': Zenoh over TLS with mutual authentication and "
        "access control, showing service.pem; the default endpoints become tls/",
    )

    @field_validator("listen", "connect", mode="before")
    @classmethod
    def _lists(cls, v: Any) -> Any:
        return _split_list(v)

    @field_validator("api_token")
    @classmethod
    def _token(cls, v: str | None) -> str | None:
        # an empty token (e.g. ``--api-token "$UNSET"``) would silently leave the API open: refuse it
        if v is None:
            return v
        if not v:
            raise ValueError("the API token must not be empty (leave it out to run without one)")
        if not _TOKEN_RE.fullmatch(v):
            raise ValueError("the API token may only hold letters, digits and - . _ ~ + / (then = padding)")
        return v

    @field_validator("initial_pose", mode="before")
    @classmethod
    def _pose(cls, v: Any) -> Any:
        if isinstance(v, str):
            text = v.strip()
            if text.startswith("["):  # JSON, like the other list settings from the environment
                from nav import jsonio

                try:
                    v = jsonio.loads(text)
                except ValueError:
                    raise ValueError(f"expected X,Y[,THETA] (mm, mm, rad), got {v!r}") from None
            else:
                parts = [p for p in text.replace(" ", "").split(",") if p]
                if len(parts) not in (2, 3):
                    raise ValueError(f"expected X,Y[,THETA] (mm, mm, rad), got {v!r}")
                try:
                    v = [_pose_number(p) for p in parts]
                except ValueError:
                    raise ValueError(f"expected numbers X,Y[,THETA] (mm, mm, rad; pi allowed), got {v!r}") from None
        if isinstance(v, (list, tuple)) and len(v) == 2:
            v = [*v, 0.0]
        return v

    @field_validator("initial_pose")
    @classmethod
    def _pose_finite(cls, v: tuple[float, float, float] | None) -> tuple[float, float, float] | None:
        if v is not None and not all(math.isfinite(x) for x in v):
            raise ValueError("initial pose must be finite numbers")
        return v

    @model_validator(mode="after")
    def _robot_link(self) -> "Settings":
        if self.hal != "khepera4":
            return self
        from hal.base import HalError
        from hal.khepera4 import load_calibration, parse_robot_url

        try:
            url = parse_robot_url(self.robot_url)
        except HalError as exc:
            raise ValueError(f"robot_url: {exc}") from None
        if url.dialect == "kh4server" and url.network and not self.accept_no_deadman:
            raise ValueError(
                f"robot_url: {self.robot_url} is K-Team's stock kh4server over a network link, and it has NO "
                "DEADMAN: if this service dies or the link drops, the wheels keep turning. Run our agent on the "
                "robot instead (tcp://HOST:50007, docs/real-robot.md), or pass --accept-no-deadman "
                "(KHEPERA_ACCEPT_NO_DEADMAN=1) to take that risk")
        if self.calibration is not None:
            try:
                load_calibration(self.calibration)
            except HalError as exc:
                raise ValueError(f"calibration: {exc}") from None
        return self

    @field_validator("controller_id")
    @classmethod
    def _controller_id(cls, v: str) -> str:
        if not isinstance(v, str) or not _CONTROLLER_ID_RE.fullmatch(v):
            raise ValueError("controller id must be 1 to 64 characters among letters, digits and ._:@/+-")
        return v

    @field_validator("prefix")
    @classmethod
    def _prefix(cls, v: str) -> str:
        from hal.keys import validate_prefix

        return validate_prefix(v)

    @field_validator("zenoh_config")
    @classmethod
    def _zconf(cls, v: str | None) -> str | None:
        if v is not None and not os.path.isfile(v):
            raise ValueError(f"zenoh config file not found: {v}")
        return v

    @field_validator("tls")
    @classmethod
    def _tls(cls, v: str | None) -> str | None:
        if v is not None:
            from hal.zenoh_config import tls_files

            tls_files(v, "service")  # ValueError naming the missing file
        return v

    # -- derived -----------------------------------------------------------------------------
    def _default(self, endpoint: str) -> list[str]:
        if self.zenoh_config:
            return []
        if self.tls:
            from hal.zenoh_config import tls_endpoints

            return tls_endpoints([endpoint])
        return [endpoint]

    @property
    def listen_endpoints(self) -> list[str]:
        if self.listen is not None:
            return list(self.listen)
        return self._default(DEFAULT_LISTEN)

    @property
    def connect_endpoints(self) -> list[str]:
        if self.connect is not None:
            return list(self.connect)
        return self._default(DEFAULT_CONNECT)

    def zenoh_conf(self):
        """The service's :class:`zenoh.Config` (:func:`hal.zenoh_config.make_config`); ValueError
        for unusable settings."""
        from hal.zenoh_config import make_config

        return make_config(listen=self.listen_endpoints, connect=self.connect_endpoints,
                           config_file=self.zenoh_config, tls_dir=self.tls, tls_role="service",
                           prefix=self.prefix)

    @property
    def stale_s(self) -> float:
        return self.stale_ms / 1000.0

    def map_limits(self):
        from nav.world import MapLimits

        return MapLimits(
            max_obstacles=self.max_obstacles,
            max_points_per_polygon=self.max_points_per_polygon,
            max_total_points=self.max_total_points,
            max_abs_coordinate_mm=self.max_abs_coordinate_mm,
        )

    def db_path(self) -> Path:
        return Path(self.db).expanduser()

    def recording_path(self) -> Path:
        if self.recording_dir:
            return Path(self.recording_dir).expanduser()
        if str(self.db) == ":memory:":
            import tempfile

            return Path(tempfile.gettempdir()) / "khepera-nav-recordings"
        return self.db_path().parent / "recordings"


# -- command line ------------------------------------------------------------------------------
class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2
        self.exit(2, f"{self.prog}: error: {message}\n")


#: flag -> (field, help); flags default to "not given" so that the environment applies
_FLAGS: list[tuple[str, str, dict]] = [
    ("--host", "host", {"metavar": "ADDR", "help": "REST bind address (default 127.0.0.1)"}),
    ("--port", "port", {"type": int, "metavar": "PORT", "help": "REST port (default 8000; 0: any free port)"}),
    ("--hal", "hal", {"metavar": "NAME", "help": "HAL backend: sim (default) or khepera4"}),
    ("--robot-url", "robot_url", {"metavar": "URL", "help": f"khepera4 agent URL (default {DEFAULT_ROBOT_URL})"}),
    ("--accept-no-deadman", "accept_no_deadman",
     {"action": "store_const", "const": True,
      "help": "allow kh4server+tcp:// (K-Team's stock server over a network link, which has no deadman)"}),
    ("--calibration", "calibration", {"metavar": "FILE",
                                      "help": "khepera4: calibration file written by 'khepera-nav calibrate'"}),
    ("--initial-pose", "initial_pose", {"metavar": "X,Y,THETA",
                                         "help": "khepera4: the robot's pose at start, mm,mm,rad (e.g. 200,0,pi/4); "
                                         "without it missions are refused (409 pose_unknown) until POST /robot/pose"}),
    ("--controller-id", "controller_id", {"metavar": "ID",
                                          "help": "id in the wheel commands (default service-<hostname>-<pid>)"}),
    ("--db", "db", {"metavar": "PATH", "help": "SQLite database (default $XDG_DATA_HOME/khepera-nav/khepera.db)"}),
    ("--control-hz", "control_hz", {"type": float, "metavar": "HZ", "help": "control loop rate (default 50, max 200)"}),
    ("--controller", "controller", {"metavar": "NAME", "help": "tracking controller: smc (default) or kanayama"}),
    ("--stale-ms", "stale_ms", {"type": float, "metavar": "MS", "help": "odometry staleness limit (default 300)"}),
    ("--speed", "default_speed_mm_s", {"type": float, "metavar": "MM_S", "help": "default cruise speed (200)"}),
    ("--max-speed", "max_speed_mm_s", {"type": float, "metavar": "MM_S", "help": "largest cruise speed (800)"}),
    ("--accel", "accel_mm_s2", {"type": float, "metavar": "MM_S2", "help": "reference acceleration (300)"}),
    ("--tolerance", "default_tolerance_mm", {"type": float, "metavar": "MM", "help": "default goal tolerance (20)"}),
    ("--margin", "default_margin_mm", {"type": float, "metavar": "MM", "help": "default planning margin (10)"}),
    ("--no-latency-compensation", "latency_compensation",
     {"action": "store_const", "const": False, "help": "use odometry poses as they are (no prediction)"}),
    ("--fixed-gains", "normalise_gains",
     {"action": "store_const", "const": False, "help": "use the SMC's default k0 at every speed"}),
    ("--diverge-mm", "diverge_mm", {"type": float, "metavar": "MM", "help": "lateral error bound (150)"}),
    ("--goal-timeout-s", "goal_timeout_s", {"type": float, "metavar": "S", "help": "settling time allowed (20)"}),
    ("--rt-priority", "rt_priority", {"type": int, "metavar": "N",
                                      "help": "real-time priority of the control thread, 0 = off (10)"}),
    ("--python-gc", "loop_gc", {"action": "store_const", "const": False,
                                "help": "leave Python's garbage collection automatic (default: between control ticks)"}),
    ("--replan-in", "replan_in", {"choices": ("process", "thread", "tick"),
                                  "help": "where replannings run: process (default), thread, tick"}),
    ("--replan-budget-ms", "replan_budget_ms", {"type": float, "metavar": "MS",
                                                "help": "one replanning's time budget (40 off the tick, 12 in it)"}),
    ("--trace-hz", "trace_hz", {"type": float, "metavar": "HZ", "help": "stored trace rate (10)"}),
    ("--state-hz", "state_hz", {"type": float, "metavar": "HZ", "help": "mission/state rate while running (5)"}),
    ("--max-obstacles", "max_obstacles", {"type": int, "metavar": "N", "help": "map limit (2000)"}),
    ("--max-points-per-polygon", "max_points_per_polygon", {"type": int, "metavar": "N", "help": "map limit (1000)"}),
    ("--max-total-points", "max_total_points", {"type": int, "metavar": "N", "help": "map limit (20000)"}),
    ("--max-abs-coordinate", "max_abs_coordinate_mm", {"type": float, "metavar": "MM",
                                                       "help": "largest |x| or |y| in maps, goals, poses (1e7)"}),
    ("--max-request-bytes", "max_request_bytes", {"type": int, "metavar": "N",
                                                   "help": "largest request body accepted (16777216)"}),
    ("--plan-timeout-s", "plan_timeout_s", {"type": float, "metavar": "S",
                                            "help": "time one planning may take (1.0); then no_path too_complex"}),
    ("--plan-memory-mb", "plan_memory_mb", {"type": float, "metavar": "MIB",
                                            "help": "working memory one planning may build (150)"}),
    ("--api-token", "api_token", {"metavar": "TOKEN",
                                  "help": "require 'Authorization: Bearer TOKEN' on requests that change state"}),
    ("--no-record", "record", {"action": "store_const", "const": False,
                               "help": "do not record missions (default: each to recording_dir/ID.mcap)"}),
    ("--recording-dir", "recording_dir", {"metavar": "DIR", "help": "mission recordings (default: next to --db)"}),
    ("--recording-keep", "recording_keep", {"type": int, "metavar": "N", "help": "keep the newest N recordings (100)"}),
    ("--recording-max-mb", "recording_max_mb", {"type": float, "metavar": "MB",
                                                 "help": "and at most this many MB of recordings (1000)"}),
    ("--foxglove-port", "foxglove_port", {"type": int, "metavar": "PORT",
                                          "help": "serve the recording channels live to Foxglove (WebSocket; off)"}),
    ("--foxglove-host", "foxglove_host", {"metavar": "ADDR", "help": "Foxglove server address (127.0.0.1)"}),
    ("--log-level", "log_level", {"metavar": "LEVEL", "help": "uvicorn log level (warning)"}),
]


def build_parser() -> argparse.ArgumentParser:
    from hal.zenoh_config import add_zenoh_args

    p = _Parser(
        prog="khepera-service",
        description="Khepera IV controller service: REST API, control loop, Zenoh peer. "
        "Every option can also come from a KHEPERA_<NAME> environment variable; a flag wins.",
        epilog=f"Zenoh: listens on {DEFAULT_LISTEN} and connects to {DEFAULT_CONNECT} (sim_robot's default) "
        "unless --listen / --connect / --zenoh-config is given. REST on http://127.0.0.1:8000 by default.",
    )
    for flag, dest, kw in _FLAGS:
        p.add_argument(flag, dest=dest, default=argparse.SUPPRESS, **kw)
    add_zenoh_args(p, tls_role="service")
    for action in p._actions:  # the zenoh flags too: "not given" lets the environment apply
        if action.dest in ("listen", "connect", "prefix", "zenoh_config", "tls"):
            action.default = argparse.SUPPRESS
    return p


def _one_line(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors():
        loc = ".".join(str(x) for x in err.get("loc", ())) or "settings"
        msg = err.get("msg", "invalid")
        parts.append(f"{loc}: {msg}")
    return "; ".join(parts)


def parse_settings(argv: list[str] | None = None, parser: argparse.ArgumentParser | None = None) -> Settings:
    """Settings from the environment and ``argv`` (flags win). Exits 2 with one line on bad
    input."""
    parser = parser or build_parser()
    ns = parser.parse_args(argv)
    given = {k: v for k, v in vars(ns).items() if not k.startswith("_")}
    try:
        return Settings(**given)
    except ValidationError as exc:
        parser.error(_one_line(exc))
    raise AssertionError("unreachable")  # pragma: no cover
