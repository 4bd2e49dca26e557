"""The FastAPI application: ``create_app(settings)``.

Everything with a lifetime (the Zenoh session, the HAL backend, the database, the writer and
control threads) is created in the app's lifespan and closed after it; nothing lives in module
globals. Request handlers reach it through ``request.app.state.ctx`` (:class:`ServiceContext`),
each part by its typed dependency (:mod:`service.deps`: ``Missions``, ``Hal``, ``Settings``...).
Domain errors (:mod:`service.errors`) become HTTP answers in one handler
(:func:`service.http_errors.domain_error_handler`).

Tests may inject a HAL backend (``create_app(settings, backend=...)``) and run without Zenoh
(``zenoh_enabled=False``).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from hal.abilities import Arbitrated, LinkErrors, PoseAware, ProximitySensor, SampleSource, UltrasonicSensor
from hal.base import HalError, RobotInterface
from hal.keys import Keys
from nav import jsonio
from service.alarms import AlarmBoard
from service.bus import Bus
from service.control import ControlLoop, LoopCallbacks
from service.errors import DomainError
from service.http_errors import domain_error_handler
from service.maps import MapRegistry
from service.missions import MissionManager
from service.settings import Settings
from service.store import Store, StoreWriter

__all__ = ["ServiceContext", "create_app"]

log = logging.getLogger("service")

VERSION = "0.1.0"


@dataclass
class ServiceContext:
    settings: Settings
    keys: Keys
    store: Store
    writer: StoreWriter
    hal: RobotInterface
    loop: ControlLoop
    bus: Bus
    maps: MapRegistry
    missions: MissionManager
    session: Any = None
    started_at: float = field(default_factory=time.time)
    interrupted_at_start: list[str] = field(default_factory=list)
    #: why bringing the backend up (configure + activate) failed, None when it did not
    connect_error: str | None = None
    recorder: Any = None  # service.recording.recorder.Recorder, when recording or live serving
    alarms: Any = None
    sensor_publisher: Any = None  # _SensorPublisher of a khepera4 backend

    @property
    def hal_error(self) -> str | None:
        """Why the robot is not connected: the bring-up failure, else (while not connected)
        the backend's newest link error (a polling backend reconnects by itself)."""
        if self.connect_error is not None:
            return self.connect_error
        hal = self.hal
        if isinstance(hal, LinkErrors) and not hal.connected:
            return hal.last_error
        return None


#: POST endpoints that change nothing (no state, nothing stored, nothing moves): they stay open
#: when an API token is set, like every GET (docs/security.md)
OPEN_POSTS = frozenset({"/plan"})
_READ_METHODS = ("GET", "HEAD", "OPTIONS")
#: a refused body is not read to its end: the connection cannot carry another request
_CLOSE = {"Connection": "close"}


def _error(status: int, code: str, message: str, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse(status_code=status, headers=headers, content={"detail": {"code": code, "message": message}})


class _GuardMiddleware:
    """Pure ASGI (cheaper than BaseHTTPMiddleware), in front of every HTTP request:

    1. when an API token is set, a request that may change state (any method but GET, HEAD and
       OPTIONS, except :data:`OPEN_POSTS`) needs ``Authorization: Bearer TOKEN`` (compared in
       constant time, :func:`service.deps.token_ok`), else ``401 unauthorized`` with a
       ``WWW-Authenticate: Bearer`` header; the body is not even read;
    2. a body over ``max_request_bytes`` is refused with ``413 request_too_large``, whether it
       announces its length (``Content-Length``) or streams in chunks: the body is read here,
       counted, and handed on in one piece (so it is held in memory at most once, bounded).
    """

    def __init__(self, app, settings: Settings) -> None:
        self.app = app
        self.settings = settings

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", ())}
        method = scope.get("method", "GET")
        token = self.settings.api_token
        if token and method not in _READ_METHODS and scope.get("path") not in OPEN_POSTS:
            from service.deps import token_ok

            if not token_ok(headers, token):
                given = "authorization" in headers
                challenge = 'Bearer realm="khepera-nav"' + (', error="invalid_token"' if given else "")
                return await _error(401, "unauthorized",
                                    ("wrong API token" if given else "missing API token")
                                    + ": this request changes state and needs 'Authorization: Bearer TOKEN'",
                                    {"WWW-Authenticate": challenge})(scope, receive, send)
        limit = self.settings.max_request_bytes
        length = headers.get("content-length")
        if length is not None and length.strip().isdigit() and int(length) > limit:
            return await _error(413, "request_too_large",
                                f"request body of {int(length)} bytes exceeds the limit of {limit} bytes "
                                "(max_request_bytes)", _CLOSE)(scope, receive, send)
        if method in _READ_METHODS and length is None and "transfer-encoding" not in headers:
            return await self.app(scope, receive, send)
        # read the body (chunked or not), counting
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":  # the client went away
                return None
            body = message.get("body", b"")
            size += len(body)
            if size > limit:
                return await _error(413, "request_too_large",
                                    f"request body exceeds the limit of {limit} bytes (max_request_bytes)", _CLOSE)(
                    scope, receive, send)
            chunks.append(body)
            if not message.get("more_body", False):
                break
        replayed = False

        async def replay():
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": b"".join(chunks), "more_body": False}
            return await receive()

        return await self.app(scope, replay, send)


_HTTP_CODES = {400: "bad_request", 401: "unauthorized", 404: "not_found", 405: "method_not_allowed",
               413: "request_too_large", 415: "unsupported_media_type"}


def _openapi(app: FastAPI, settings: Settings) -> dict:
    """FastAPI's OpenAPI document, completed with what the middleware and the handlers add:
    every 422 is :class:`service.schemas.UnprocessableBody` (the service's ``{"code", "message"}``
    or FastAPI's list of validation errors), every operation with a body may answer 413, and with
    an API token every operation that changes state declares the bearer scheme and its 401."""
    if app.openapi_schema:
        return app.openapi_schema
    from fastapi.openapi.utils import get_openapi
    from pydantic.json_schema import models_json_schema

    from service.schemas import ErrorBody, UnprocessableBody

    schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    comps = schema.setdefault("components", {}).setdefault("schemas", {})
    _, defs = models_json_schema([(UnprocessableBody, "validation"), (ErrorBody, "validation")],
                                 ref_template="#/components/schemas/{model}")
    for name, d in defs.get("$defs", {}).items():
        comps.setdefault(name, d)

    def error(description: str, model: str = "ErrorBody") -> dict:
        return {"description": description,
                "content": {"application/json": {"schema": {"$ref": f"#/components/schemas/{model}"}}}}

    if settings.api_token:
        schema["components"]["securitySchemes"] = {"bearer": {"type": "http", "scheme": "bearer",
                                                              "description": "the service's --api-token"}}
    for path, item in schema.get("paths", {}).items():
        for method, op in item.items():
            if not isinstance(op, dict) or "responses" not in op:
                continue
            responses = op["responses"]
            if "422" in responses or op.get("parameters") or op.get("requestBody"):
                old = responses.get("422", {}).get("description")
                responses["422"] = error(old if old and old != "Validation Error" else
                                         "unusable input (the message or loc names the field)", "UnprocessableBody")
            if op.get("requestBody"):
                responses.setdefault("413", error(f"request_too_large: body over {settings.max_request_bytes} bytes"))
            if settings.api_token and method.upper() not in _READ_METHODS and path not in OPEN_POSTS:
                op["security"] = [{"bearer": []}]
                responses.setdefault("401", error("unauthorized: missing or wrong 'Authorization: Bearer TOKEN'"))
    app.openapi_schema = schema
    return schema


def _open_zenoh(settings: Settings):
    import zenoh

    return zenoh.open(settings.zenoh_conf())


def _make_backend(settings: Settings, session: Any) -> RobotInterface:
    from hal.registry import create

    if settings.hal == "sim":
        return create("sim", session=session, prefix=settings.prefix, stale_s=settings.stale_s,
                      controller_id=settings.controller_id)
    # the agent may come up after the service: the backend keeps trying (its reconnect backoff)
    from hal.khepera4 import parse_robot_url

    url = parse_robot_url(settings.robot_url)
    if url.dialect == "kh4server" and url.network and not settings.accept_no_deadman:  # Settings refuses it too
        raise HalError(f"{settings.robot_url}: K-Team's stock kh4server over a network link has no deadman; "
                       "pass --accept-no-deadman to drive it anyway")
    return create("khepera4", transport=settings.robot_url, stale_s=settings.stale_s, wait_for_link=True,
                  initial_pose=tuple(settings.initial_pose) if settings.initial_pose is not None else None,
                  calibration=settings.calibration)


class _OdomPublisher:
    """Publishes on ``{prefix}/odom`` the odometry of a backend that does not put it on Zenoh
    itself (khepera4: the robot's agent speaks the line protocol, not Zenoh), so that exactly one
    process, the service, publishes that robot's odometry. Called from the backend's I/O thread
    (and from ``POST /robot/pose``): samples go out in ``seq`` order, an older one is dropped;
    a Zenoh error is counted, never raised."""

    def __init__(self, session: Any, keys: Keys) -> None:
        self._pub = session.declare_publisher(keys.odom, express=True)
        self._lock = threading.Lock()
        self._last_seq: int | None = None
        self.published = 0
        self.errors = 0

    def __call__(self, state) -> None:

        with self._lock:
            if self._pub is None or (self._last_seq is not None and state.seq <= self._last_seq):
                return
            self._last_seq = state.seq
            try:
                self._pub.put(jsonio.dumps(state.to_odom()))
                self.published += 1
            except Exception as exc:  # noqa: BLE001 - publishing must never stop the robot's I/O
                self.errors += 1
                if self.errors <= 5:
                    log.warning("zenoh publish on odom failed: %s", exc)

    def close(self) -> None:
        with self._lock:
            pub, self._pub = self._pub, None
        if pub is not None:
            with contextlib.suppress(Exception):
                pub.undeclare()


@runtime_checkable
class Khepera4Like(Protocol):
    """A backend that tells whether the robot side has a deadman (hal.khepera4)."""

    has_deadman: bool


class _SensorPublisher:
    """Publishes on ``{prefix}/sensors/proximity`` and ``{prefix}/sensors/ultrasonic`` the IR and
    ultrasonic readings of a backend that does not put them on Zenoh itself (khepera4: read
    through the line protocol), the same payloads as sim_robot's: one publisher per key (start
    sim_robot with ``--no-zenoh-sensors`` when it serves the line protocol to this service).
    A thread polls the backend's newest readings every ``period_s`` and publishes each new one
    (a new stamp) once; a Zenoh error is counted, never raised."""

    def __init__(self, session: Any, keys: Keys, hal: Any, period_s: float = 0.05) -> None:
        self._hal = hal
        self._period_s = float(period_s)
        self._pubs = {"proximity": session.declare_publisher(keys.proximity),
                      "ultrasonic": session.declare_publisher(keys.ultrasonic)}
        self._last: dict[str, float] = {}
        self._seq = {"proximity": 0, "ultrasonic": 0}
        self.published = 0
        self.errors = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sensor-publisher", daemon=True)
        self._thread.start()

    def _readings(self):
        hal = self._hal
        if isinstance(hal, ProximitySensor):
            yield "proximity", "values", hal.proximity_reading()
        if isinstance(hal, UltrasonicSensor):
            yield "ultrasonic", "ranges_mm", hal.ultrasonic_reading()

    def _run(self) -> None:
        while not self._stop.wait(self._period_s):
            try:
                for key, name, reading in self._readings():
                    if reading is None or self._last.get(key) == reading[1]:
                        continue
                    self._last[key] = reading[1]
                    self._seq[key] += 1
                    doc = {"stamp": reading[1], "seq": self._seq[key], name: list(reading[0])}
                    self._pubs[key].put(jsonio.dumps(doc))
                    self.published += 1
            except Exception as exc:  # noqa: BLE001 - never stop on a Zenoh error
                self.errors += 1
                if self.errors <= 5:
                    log.warning("zenoh publish of a sensor reading failed: %s", exc)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        for pub in self._pubs.values():
            with contextlib.suppress(Exception):
                pub.undeclare()


def _bring_up(hal: RobotInterface) -> str | None:
    """Configure and activate the backend once; the error message if that failed. A backend
    whose robot may come later keeps trying on its own (``hal.polling.PollingBackend``'s
    reconnect backoff, ``wait_for_link``): the service does not retry."""
    try:
        hal.connect()
        hal.activate()
    except HalError as exc:
        log.warning("the %s backend could not be brought up: %s", hal.name, exc)
        return str(exc)
    return None


def create_app(settings: Settings | None = None, *, backend: RobotInterface | None = None,
               zenoh_enabled: bool = True) -> FastAPI:
    """The service's ASGI app. ``backend``: use this HAL backend instead of ``settings.hal``'s
    (tests); ``zenoh_enabled=False``: no Zenoh session (the ``sim`` backend then needs one, so
    give a ``backend``)."""
    settings = settings or Settings()

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        ctx = _start(settings, backend, zenoh_enabled)
        app.state.ctx = ctx
        try:
            yield
        finally:
            _stop(ctx)
            app.state.ctx = None

    app = FastAPI(
        title="Khepera IV navigation service",
        version=VERSION,
        description="Plans collision-free paths for the Khepera IV (turning point, free segments, "
        "exact planner) and drives them with the sliding mode controller. Units: mm, mm/s, rad.",
        lifespan=lifespan,
    )
    app.state.settings = settings

    # every domain error (service.errors) -> its status (the table of service.http_errors)
    app.add_exception_handler(DomainError, domain_error_handler)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        from service.schemas import unknown_field_detail

        # an unknown field (a typo): the service's shape, naming the field and the nearest valid one
        unknown = unknown_field_detail(exc.errors())
        if unknown is not None:
            return JSONResponse(status_code=422, content={"detail": unknown})
        # FastAPI's own shape, made JSON-safe: the offending input may be NaN or Infinity (-> null)
        return JSONResponse(status_code=422, content={"detail": jsonio.sanitize(jsonable_encoder(exc.errors()))})

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException):
        # FastAPI's and Starlette's own errors (unparsable body, unknown route, wrong method) in the
        # service's shape: {"detail": {"code", "message"}}, same status
        detail = exc.detail
        if not (isinstance(detail, dict) and "code" in detail):
            code = _HTTP_CODES.get(exc.status_code, f"http_{exc.status_code}")
            message = str(detail)
            cause = exc.__cause__
            if exc.status_code == 400 and cause is not None:  # the body could not be parsed
                code = "invalid_body"
                why = "nested too deeply" if isinstance(cause, RecursionError) else str(cause).split("\n")[0][:200]
                message = f"the request body could not be parsed as JSON: {type(cause).__name__}: {why}"
            detail = {"code": code, "message": message}
        return JSONResponse(status_code=exc.status_code, content={"detail": detail}, headers=exc.headers)

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception):  # pragma: no cover - a bug, but no stack trace out
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return JSONResponse(status_code=500, content={"detail": {
            "code": "internal_error", "message": f"{type(exc).__name__} (see the service log)"}})

    app.add_middleware(_GuardMiddleware, settings=settings)
    app.openapi = lambda: _openapi(app, settings)  # type: ignore[method-assign]

    from service.routers import health, maps, missions, plan, robot

    for r in (health, maps, plan, missions, robot):
        app.include_router(r.router)

    # the live dashboard: the page at /, its static files, /scenarios, /ui/config, /ws/live
    from fastapi.staticfiles import StaticFiles

    from service.routers import live

    app.include_router(live.router)
    app.mount("/static", StaticFiles(directory=live.STATIC_DIR), name="static")
    return app


def _start(settings: Settings, backend: RobotInterface | None, zenoh_enabled: bool) -> ServiceContext:
    keys = Keys(settings.prefix)
    store = Store(settings.db_path())
    interrupted = store.mark_interrupted()
    if interrupted:
        log.warning("marked %d mission(s) interrupted by an earlier stop: %s", len(interrupted), interrupted)
    session = None
    closers: list = [store.close]
    try:
        if zenoh_enabled:
            session = _open_zenoh(settings)
            closers.append(session.close)
        bus = Bus(session, keys)
        closers.append(bus.close)
        hal = backend if backend is not None else _make_backend(settings, session)
        sensors = None
        hal.stale_s = settings.stale_s  # one staleness limit: the backend's `connected` is the service's
        if settings.initial_pose is not None and not isinstance(hal, PoseAware):
            log.warning("--initial-pose is ignored: the %s backend knows its pose (POST /robot/pose moves it)",
                        hal.name)
        elif isinstance(hal, PoseAware) and not hal.pose_known:
            log.warning("the robot's pose is unknown (%s backend): missions are refused (409 pose_unknown) until "
                        "POST /robot/pose or --initial-pose X,Y,THETA", hal.name)
        if session is not None and isinstance(hal, SampleSource) and hal.on_sample is None:
            publisher = _OdomPublisher(session, keys)  # before connect(): from the first sample on
            hal.on_sample = publisher
            closers.append(publisher.close)
            if isinstance(hal, (ProximitySensor, UltrasonicSensor)):
                sensors = _SensorPublisher(session, keys, hal)
                closers.append(sensors.close)
            if isinstance(hal, Khepera4Like) and not hal.has_deadman:
                log.warning("the robot (%s) has NO DEADMAN: K-Team's stock kh4server keeps the wheels turning if "
                            "this service dies or the link drops", settings.robot_url)
        alarms = AlarmBoard(bus.alarm)
        bus.watch(hal.controller_id if isinstance(hal, Arbitrated) else settings.controller_id, alarms)
        loop_cb = LoopCallbacks()
        loop = ControlLoop(hal, settings.control_hz, settings.stale_s, loop_cb, rt_priority=settings.rt_priority,
                           manage_gc=settings.loop_gc, alarms=alarms, replan_in=settings.replan_in)
        writer = StoreWriter(store)
        maps = MapRegistry(store, settings.map_limits())
        recorder, tee = _start_recorder(settings, session, keys, maps, bus)
        if recorder is not None:
            closers.append(recorder.close)
        manager = MissionManager(settings, store, writer, hal, loop, tee, maps)
        manager.attach(loop_cb)
        loop_cb.telemetry = tee.telemetry
        loop_cb.path = tee.path  # a replan's new Path document
        loop_cb.perception = bus.perception
        bus.watch_contacts(loop.note_contact)
        ctx = ServiceContext(settings=settings, keys=keys, store=store, writer=writer, hal=hal, loop=loop, bus=bus,
                             maps=maps, missions=manager, session=session, interrupted_at_start=interrupted,
                             recorder=recorder, alarms=alarms)

        ctx.sensor_publisher = sensors  # closed in _stop
        ctx.connect_error = _bring_up(hal)
        loop.start()
        return ctx
    except BaseException:
        for close in reversed(closers):
            with contextlib.suppress(Exception):
                close()
        raise


def _start_recorder(settings: Settings, session: Any, keys: Keys, maps: MapRegistry, bus: Bus):
    """(recorder or None, the bus the mission manager and the control loop publish on)."""
    if not settings.record and settings.foxglove_port is None:
        return None, bus
    from service.recording.recorder import TeeBus, from_settings

    recorder = from_settings(settings, session, keys, maps)
    if recorder is None:
        return None, bus
    recorder.start()
    return recorder, TeeBus(bus, recorder)


def _stop(ctx: ServiceContext) -> None:
    steps = [
        ("missions", ctx.missions.shutdown),
        ("recorder", ctx.recorder.close if ctx.recorder is not None else (lambda: None)),
        ("control loop", ctx.loop.stop),
        ("sensor publisher", getattr(getattr(ctx, "sensor_publisher", None), "close", lambda: None)),
        ("hal", ctx.hal.close),  # deactivates (wheels stopped) when active, then releases
        ("writer", ctx.writer.close),
        ("bus", ctx.bus.close),
        ("zenoh", (lambda: ctx.session.close()) if ctx.session is not None else (lambda: None)),
        ("store", ctx.store.close),
    ]
    for name, fn in steps:
        try:
            fn()
        except Exception:  # noqa: BLE001 - keep shutting down
            log.exception("shutdown: %s failed", name)
