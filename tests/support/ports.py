"""Free loopback ports that stay distinct across parallel test processes (pytest-xdist workers,
the serial pass, another checkout's suite running at the same time).

``service.launch.free_port`` asks the kernel for an ephemeral port and lets it go again: the
port is free a moment ago, but another worker, or any outgoing connection (whose source port
the kernel takes from the same ephemeral range), may take it before the child process binds
it. Here every test process instead claims a block of ports *below* the ephemeral range
(``/proc/sys/net/ipv4/ip_local_port_range``, so no outgoing connection ever uses them) by
binding the block's first port (a sentinel socket held for the life of the process: no other
process can claim the same block), then hands out the block's other ports one after the other,
each checked free (bound without ``SO_REUSEADDR``, so a port still in TIME_WAIT is skipped
too). A process prefers the block of its xdist worker number (``gw0`` -> 1, ``gw1`` -> 2, ...;
no worker -> 0) and takes the next free block otherwise. When no block can be claimed (a
narrow port space), it falls back to the kernel's ephemeral ports.
"""

from __future__ import annotations

import itertools
import os
import socket
import threading

from service.launch import free_port as kernel_free_port

__all__ = ["BLOCK_SIZE", "FIRST_PORT", "free_port", "port_block"]

#: the lowest port handed out, and the ports per block (the first one is the sentinel)
FIRST_PORT = 20000
BLOCK_SIZE = 500

_lock = threading.Lock()
_state: dict = {"pid": None, "sentinel": None, "block": None, "next": None}


def _ephemeral_low() -> int:
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range") as fh:
            return int(fh.read().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768  # Linux's default


def _preferred_block() -> int:
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    return int(worker[2:]) + 1 if worker.startswith("gw") and worker[2:].isdigit() else 0


def _bindable(port: int, host: str = "127.0.0.1") -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def _claim() -> None:
    """Claim a block for this process (called with the lock held)."""
    _state.update(pid=os.getpid(), sentinel=None, block=None, next=None)
    blocks = max(0, (min(_ephemeral_low(), 65536) - FIRST_PORT) // BLOCK_SIZE)
    if blocks == 0:
        return
    first = _preferred_block() % blocks
    for k in [*range(first, blocks), *range(0, first)]:
        start = FIRST_PORT + k * BLOCK_SIZE
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            s.bind(("127.0.0.1", start))
        except OSError:
            s.close()
            continue
        _state.update(sentinel=s, block=(start + 1, start + BLOCK_SIZE),
                      next=itertools.cycle(range(start + 1, start + BLOCK_SIZE)))
        return


def port_block() -> tuple[int, int] | None:
    """This process's block of ports ``[first, end)`` (None: the kernel's ephemeral ports)."""
    with _lock:
        if _state["pid"] != os.getpid():
            _claim()
        return _state["block"]


def free_port(host: str = "127.0.0.1") -> int:
    """A loopback TCP port that is free now and that no other test process hands out."""
    with _lock:
        if _state["pid"] != os.getpid():  # first call, or a forked child: claim a block of its own
            _claim()
        if _state["next"] is not None and host == "127.0.0.1":
            for _ in range(BLOCK_SIZE):
                port = next(_state["next"])
                if _bindable(port, host):
                    return port
    return kernel_free_port(host)
