"""Helpers for tests that start real processes and talk to them over loopback Zenoh.

    from tests.procs import free_port, start_sim_robot, zenoh_session

    port = free_port()
    with start_sim_robot(port, ["--rate", "100"]) as proc, zenoh_session(port) as session:
        ...

Every process started here is terminated when the ``with`` block ends, whatever happens
inside (SIGTERM, then SIGKILL after ``term_timeout``). Its stdout/stderr are drained in the
background into ``proc.stdout_lines`` / ``proc.stderr_lines`` (lists of str), so a chatty
process never blocks on a full pipe; ``proc.ready_match`` is the ``re.Match`` of the ready
line.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SIM_READY = re.compile(r"^sim_robot ready:")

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


class ProcessFailed(RuntimeError):
    """A managed process exited or never printed its ready line."""


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free on ``host`` a moment ago (bind to port 0)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((host, 0))
        return s.getsockname()[1]


def python_env(extra: Mapping[str, str] | None = None) -> dict[str, str]:
    """The environment for a child Python: the repo on PYTHONPATH, unbuffered output."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
    env["PYTHONUNBUFFERED"] = "1"
    if extra:
        env.update(extra)
    return env


def wait_for(predicate: Callable[[], object], timeout: float, interval: float = 0.01):
    """Poll ``predicate`` until it returns something truthy (returned) or ``timeout`` passes
    (returns the last falsy value)."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value or time.monotonic() >= deadline:
            return value
        time.sleep(interval)


def stop_process(proc: subprocess.Popen, term_timeout: float = 3.0) -> int:
    """SIGTERM, wait up to ``term_timeout``, then SIGKILL. Returns the exit code."""
    if proc.poll() is None:
        try:
            proc.send_signal(signal.SIGTERM)
            proc.wait(term_timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5.0)
        except ProcessLookupError:
            pass
    return proc.wait(5.0)


def _drain(stream, lines: list[str], on_line: Callable[[str], None] | None) -> None:
    try:
        for raw in iter(stream.readline, ""):
            line = raw.rstrip("\n")
            lines.append(line)
            if on_line is not None:
                on_line(line)
    except (ValueError, OSError):
        pass
    finally:
        with contextlib.suppress(Exception):
            stream.close()


@contextlib.contextmanager
def managed_process(
    cmd: Sequence[str],
    ready_pattern: str | re.Pattern | None = None,
    timeout: float = 15.0,
    *,
    env: Mapping[str, str] | None = None,
    cwd: str | os.PathLike | None = None,
    term_timeout: float = 3.0,
    ready_stream: str = "stdout",
) -> Iterator[subprocess.Popen]:
    """Start ``cmd``, wait (up to ``timeout`` s) for a line matching ``ready_pattern`` on
    ``ready_stream`` ("stdout" or "stderr"; None: don't wait), yield the Popen, and always
    stop it afterwards. Raises :class:`ProcessFailed` (with the output so far) if the process
    exits or stays silent before it is ready."""
    pattern = re.compile(ready_pattern) if isinstance(ready_pattern, str) else ready_pattern
    ready = threading.Event()
    proc = subprocess.Popen(
        list(cmd),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        bufsize=1,
        env=python_env(env),
        cwd=str(cwd or ROOT),
        start_new_session=True,  # a Ctrl-C on pytest does not hit the child twice
    )
    proc.stdout_lines = []  # type: ignore[attr-defined]
    proc.stderr_lines = []  # type: ignore[attr-defined]
    proc.ready_match = None  # type: ignore[attr-defined]

    def on_line(line: str) -> None:
        if pattern is not None and not ready.is_set():
            m = pattern.search(line)
            if m:
                proc.ready_match = m  # type: ignore[attr-defined]
                ready.set()

    threads = [
        threading.Thread(
            target=_drain,
            args=(proc.stdout, proc.stdout_lines, on_line if ready_stream == "stdout" else None),  # type: ignore[attr-defined]
            daemon=True,
        ),
        threading.Thread(
            target=_drain,
            args=(proc.stderr, proc.stderr_lines, on_line if ready_stream == "stderr" else None),  # type: ignore[attr-defined]
            daemon=True,
        ),
    ]
    for t in threads:
        t.start()
    try:
        if pattern is not None:
            deadline = time.monotonic() + timeout
            while not ready.wait(0.02):
                if proc.poll() is not None:
                    for t in threads:
                        t.join(1.0)
                    if ready.is_set():
                        break
                    raise ProcessFailed(_describe(proc, cmd, f"exited with {proc.returncode} before ready"))
                if time.monotonic() > deadline:
                    raise ProcessFailed(_describe(proc, cmd, f"not ready after {timeout} s"))
        yield proc
    finally:
        stop_process(proc, term_timeout)
        for t in threads:
            t.join(2.0)


def _describe(proc: subprocess.Popen, cmd: Sequence[str], what: str) -> str:
    out = "\n".join(getattr(proc, "stdout_lines", [])[-20:])
    err = "\n".join(getattr(proc, "stderr_lines", [])[-20:])
    return f"{' '.join(cmd)}: {what}\n--- stdout ---\n{out}\n--- stderr ---\n{err}"


def sim_robot_cmd(port: int, extra_args: Sequence[str] = ()) -> list[str]:
    """The command line of a sim_robot listening on ``tcp/127.0.0.1:{port}``."""
    return [sys.executable, "-m", "sim_robot", "--listen", f"tcp/127.0.0.1:{port}", *extra_args]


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
