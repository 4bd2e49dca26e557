"""Helpers for tests that start real processes and talk to them over loopback Zenoh.

    from tests.support.procs import free_port, start_sim_robot, zenoh_session

    port = free_port()
    with start_sim_robot(port, ["--rate", "100"]) as proc, zenoh_session(port) as session:
        ...

The processes are started by the one launcher, :mod:`service.launch` (also behind ``make
run``). Every process started here is terminated when the ``with`` block ends, whatever happens
inside (SIGTERM, then SIGKILL after ``term_timeout``). Its stdout/stderr are drained in the
background into ``proc.stdout_lines`` / ``proc.stderr_lines`` (lists of str), so a chatty
process never blocks on a full pipe; ``proc.ready_match`` is the ``re.Match`` of the ready
line. ``free_port`` is :func:`tests.support.ports.free_port`: ports distinct across the
parallel test processes.
"""

from __future__ import annotations

import contextlib
import subprocess
import threading
import time
from collections.abc import Callable, Iterator, Sequence

from service.launch import (
    ROOT,
    SIM_READY,
    ProcessFailed,
    managed_process,
    sim_robot_cmd,
    stop_process,
)
from service.launch import child_env as python_env
from tests.support.ports import free_port  # distinct across parallel test processes (see its docstring)

__all__ = [
    "ROOT",
    "JsonCollector",
    "ProcessFailed",
    "free_port",
    "managed_process",
    "python_env",
    "query_json",
    "sim_robot_cmd",
    "start_sim_robot",
    "stop_process",
    "wait_for",
    "zenoh_session",
]


def wait_for(predicate: Callable[[], object], timeout: float, interval: float = 0.01):
    """Poll ``predicate`` until it returns something truthy (returned) or ``timeout`` passes
    (returns the last falsy value)."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value or time.monotonic() >= deadline:
            return value
        time.sleep(interval)


@contextlib.contextmanager
def start_sim_robot(
    port: int, extra_args: Sequence[str] = (), timeout: float = 15.0, term_timeout: float = 3.0
) -> Iterator[subprocess.Popen]:
    """A running ``python -m sim_robot`` listening on ``tcp/127.0.0.1:{port}`` (ready line
    seen), stopped at the end of the block."""
    with managed_process(
        sim_robot_cmd(port, extra_args), SIM_READY, timeout, term_timeout=term_timeout
    ) as proc:
        yield proc


@contextlib.contextmanager
def zenoh_session(connect_port: int | Sequence[int], host: str = "127.0.0.1", listen_port: int | None = None):
    """A Zenoh peer session connected to ``tcp/{host}:{port}`` (one port or several),
    multicast off, listening nowhere unless ``listen_port`` is given; closed at the end."""
    import zenoh

    from hal.zenoh_config import make_config

    ports = [connect_port] if isinstance(connect_port, int) else list(connect_port)
    conf = make_config(
        connect=[f"tcp/{host}:{p}" for p in ports],
        listen=[f"tcp/{host}:{listen_port}"] if listen_port else [],
        multicast=False,
    )
    session = zenoh.open(conf)
    try:
        yield session
    finally:
        session.close()


class JsonCollector:
    """Subscribe ``key`` on ``session`` and keep every JSON sample as
    ``(local monotonic time, key, doc)``. Use as a context manager or call :meth:`close`."""

    def __init__(self, session, key: str) -> None:
        import json

        self._json = json
        self._lock = threading.Lock()
        self.samples: list[tuple[float, str, object]] = []
        self.bad = 0
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample) -> None:
        now = time.monotonic()
        try:
            doc = self._json.loads(sample.payload.to_bytes())
        except ValueError:
            self.bad += 1
            return
        with self._lock:
            self.samples.append((now, str(sample.key_expr), doc))

    def docs(self, since: float | None = None) -> list:
        """The payloads received (after local monotonic time ``since``)."""
        with self._lock:
            return [d for t, _, d in self.samples if since is None or t >= since]

    def latest(self):
        with self._lock:
            return self.samples[-1][2] if self.samples else None

    def clear(self) -> None:
        with self._lock:
            self.samples.clear()

    def wait_count(self, n: int, timeout: float = 5.0) -> bool:
        """Wait until at least ``n`` samples are stored."""
        return bool(wait_for(lambda: len(self.samples) >= n, timeout))

    def wait_until(self, predicate: Callable[[object], bool], timeout: float = 5.0, since: float | None = None):
        """Wait for a sample (received after ``since``) whose payload satisfies ``predicate``;
        returns it, or None on timeout."""
        def find():
            for d in self.docs(since):
                if predicate(d):
                    return d
            return None

        found = wait_for(lambda: find() is not None, timeout)
        return find() if found else None

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._sub.undeclare()

    def __enter__(self) -> "JsonCollector":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def query_json(session, selector: str, payload: str | bytes | None = None, timeout: float = 3.0):
    """``session.get`` and the first reply's JSON; raises RuntimeError on an error reply or
    no reply."""
    import json

    for reply in session.get(selector, payload=payload, timeout=timeout):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
        raise RuntimeError(f"error reply: {reply.err.payload.to_string()}")
    raise RuntimeError(f"no reply to {selector}")
