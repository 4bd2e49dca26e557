"""Latency of the C robot agent (agent/): polled revision 1 versus streaming revision 2.

    .venv/bin/python bench/bench_agent_latency.py [--seconds 6] [--delays 0,3] [--i2c-us 0]

The real ``khepera-agent`` binary (optimised host build, ``make -C agent``, against the fake
motor board) runs on loopback, twice: ``--protocol 1`` (revision 1) and the default (revision
2). A 50 Hz controller loop changes its wheel command every 10th tick (200 <-> 300 units; every
tick starts at a random 0..10 ms phase, so that it does not lock onto the agent's 10 ms stream)
and we time, on the local monotonic clock, from sending that ``D`` to the arrival of the first
odometry that reflects it. The controller follows the khepera4 backend's tick pattern
(hal/khepera4.py) for each:

- **revision 1, polled** (what the backend does with a revision-1 agent, and what a stock
  kh4server client does with ``R``): every tick sends ``D``, then ``H`` (encoders) and ``E``
  (speeds), each waiting for its reply; every 25th tick (0.5 s) also ``N`` and ``V``. The
  command shows in the ``E`` reply of the same tick; the tick is blocked for three round trips.
- **revision 2, streaming** (the backend's default): ``W,1,10,20,100`` (``@o`` odometry every
  10 ms, ``@n`` IR every 20 ms, ``@g`` ultrasonic every 100 ms); every tick only sends ``D`` (its
  ``d`` reply is read asynchronously, nothing blocks), every 25th also ``V,0``, ``V,5``, ``V,6``;
  the command shows in the next ``@o`` line.
- **revision 2, polled** (``?stream=0``), for reference: the revision-1 pattern with ``R`` for
  ``H`` (and ``N``, ``G``, ``V,k`` every 25th tick).

``--delays`` adds a one-way delay (ms) in both directions through a small TCP relay, standing in
for the robot's Wi-Fi (a few ms); 0 = direct loopback. ``--i2c-us`` makes every fake board call
sleep that long (a real I2C transaction takes a few hundred microseconds). Prints a markdown
table: cmd->odometry latency p50/p95/max, the controller tick's blocking time p50/p95, and the
age of the newest odometry when a tick starts (streaming; polled data is fresh but costs the
blocking time). Bounded run time: about 3 x seconds per delay plus start-up.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import platform
import queue
import random
import re
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from tests.support.procs import managed_process  # noqa: E402

from hal.khepera4 import STREAM_PERIODS_MS  # noqa: E402

AGENT = ROOT / "agent" / "build" / "khepera-agent"
READY = re.compile(r"^khepera-agent ready: protocol (\d+), tcp [0-9.]+:(\d+)")
#: mode -> (agent protocol revision, encoder letter or None for streaming, the aux reads every 0.5 s)
MODES = {
    "revision 1, polled": (1, "H", ("N", "V")),
    "revision 2, streaming": (2, None, ("V,0", "V,5", "V,6")),
    "revision 2, polled": (2, "R", ("N", "G", "V,0", "V,5", "V,6")),
}
AUX_EVERY = 25  # ticks: 0.5 s at 50 Hz, the backend's aux_period_s


def pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    s = sorted(values)
    return s[min(len(s) - 1, int(round(q * (len(s) - 1))))]


class DelayRelay:
    """127.0.0.1:port -> target, every chunk delivered ``delay_s`` later in each direction."""

    def __init__(self, target_port: int, delay_s: float):
        self.target_port, self.delay_s = target_port, delay_s
        self.loop = asyncio.new_event_loop()
        self.ready = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()
        self.ready.wait(5)

    def _run(self) -> None:
        asyncio.set_event_loop(self.loop)
        self.server = self.loop.run_until_complete(asyncio.start_server(self._client, "127.0.0.1", 0))
        self.port = self.server.sockets[0].getsockname()[1]
        self.ready.set()
        self.loop.run_forever()

    async def _pipe(self, reader, writer) -> None:
        q: asyncio.Queue = asyncio.Queue()

        async def deliver() -> None:
            while True:
                due, data = await q.get()
                if data is None:
                    writer.close()
                    return
                wait = due - self.loop.time()
                if wait > 0:
                    await asyncio.sleep(wait)
                writer.write(data)

        task = asyncio.ensure_future(deliver())
        while True:
            data = await reader.read(65536)
            await q.put((self.loop.time() + self.delay_s, data or None))
            if not data:
                break
        await task

    async def _client(self, reader, writer) -> None:
        r2, w2 = await asyncio.open_connection("127.0.0.1", self.target_port)
        for w in (writer, w2):
            w.get_extra_info("socket").setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        await asyncio.gather(self._pipe(reader, w2), self._pipe(r2, writer), return_exceptions=True)

    def close(self) -> None:
        # stop accepting; the relayed connections end with their end of stream (the loop
        # thread is a daemon and goes with the process)
        self.loop.call_soon_threadsafe(self.server.close)


class Link:
    """A TCP client whose reader thread stamps every line on arrival."""

    def __init__(self, port: int):
        self.sock = socket.create_connection(("127.0.0.1", port))
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.replies: queue.Queue = queue.Queue()
        self.odom: list[tuple[float, int]] = []  # (arrival, left speed)
        threading.Thread(target=self._reader, daemon=True).start()

    def _reader(self) -> None:
        buf = b""
        try:
            while True:
                chunk = self.sock.recv(65536)
                if not chunk:
                    return
                now = time.monotonic()
                buf += chunk
                *lines, buf = buf.split(b"\n")
                for raw in lines:
                    line = raw.rstrip(b"\r").decode()
                    if line.startswith("@o,"):
                        self.odom.append((now, int(line.split(",")[4])))
                    elif not line.startswith("@"):
                        self.replies.put((now, line))
        except OSError:
            return

    def cmd(self, line: str) -> tuple[float, str]:
        self.sock.sendall(line.encode() + b"\n")
        return self.replies.get(timeout=2.0)

    def close(self) -> None:
        self.sock.close()


def run_mode(port: int, mode: str, seconds: float) -> dict[str, list[float]]:
    revision, enc, aux = MODES[mode]
    link = Link(port)
    lat, block, age = [], [], []
    try:
        if revision == 2:
            assert link.cmd("Y")[1].startswith("y,2")
        else:
            assert link.cmd("B")[1].startswith("b,1,")
        assert link.cmd("C")[1] == "c"
        if enc is None:
            periods = ",".join(map(str, STREAM_PERIODS_MS))
            assert link.cmd(f"W,1,{periods}")[1] == f"w,{periods}"
        period, speed, k = 0.02, 200, 0
        rng = random.Random(7)
        next_tick = time.monotonic()
        end = next_tick + seconds
        pending: tuple[float, int] | None = None
        while next_tick < end:
            now = time.monotonic()
            if now < next_tick:
                time.sleep(next_tick - now)
            time.sleep(rng.uniform(0.0, 0.01))  # a random phase against the agent's 10 ms stream
            t0 = time.monotonic()
            k += 1
            if k % 10 == 0:
                speed = 500 - speed
                pending = (t0, speed)
            if enc is not None:
                link.cmd(f"D,{speed},{speed}")
                link.cmd(enc)
                t_e, e = link.cmd("E")
                if pending and int(e.split(",")[1]) == pending[1]:
                    lat.append(t_e - pending[0])
                    pending = None
                if k % AUX_EVERY == 0:
                    for line in aux:
                        link.cmd(line)
            else:
                if link.odom:
                    age.append(t0 - link.odom[-1][0])
                link.sock.sendall(f"D,{speed},{speed}\n".encode())
                if k % AUX_EVERY == 0:  # the backend reads the battery with requests, streaming or not
                    for line in aux:
                        link.sock.sendall(f"{line}\n".encode())
                while not link.replies.empty():
                    link.replies.get_nowait()
                if pending:  # completed later, from the reader's arrival stamps
                    for t_arr, v in reversed(link.odom):
                        if t_arr < pending[0]:
                            break
                        if v == pending[1]:
                            first = min(t for t, vv in link.odom if t >= pending[0] and vv == pending[1])
                            lat.append(first - pending[0])
                            pending = None
                            break
            block.append(time.monotonic() - t0)
            next_tick += period
        link.cmd("D,0,0")
    finally:
        link.close()
    return {"lat": lat, "block": block, "age": age}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--delays", default="0,3", help="one-way link delays to test, ms")
    ap.add_argument("--i2c-us", type=int, default=0)
    args = ap.parse_args()
    subprocess.run(["make", "-s", "-C", str(ROOT / "agent")], check=True)
    env = {"KH4FAKE_I2C_US": str(args.i2c_us)}
    rows = []
    with managed_process([str(AGENT), "--port", "0", "--protocol", "1"], READY, env=env) as rev1, \
            managed_process([str(AGENT), "--port", "0"], READY, env=env) as rev2:
        ports = {}
        for proc in (rev1, rev2):
            ports[int(proc.ready_match.group(1))] = int(proc.ready_match.group(2))
        assert sorted(ports) == [1, 2], ports
        for delay in [float(d) for d in args.delays.split(",")]:
            for mode, (revision, _enc, _aux) in MODES.items():
                port = ports[revision]
                relay = DelayRelay(port, delay / 1000.0) if delay > 0 else None
                try:
                    r = run_mode(relay.port if relay else port, mode, args.seconds)
                    rows.append((delay, mode, r))
                finally:
                    if relay:
                        relay.close()
    ms = lambda v: f"{v * 1000:.2f} ms"  # noqa: E731
    print(f"- command: `.venv/bin/python bench/bench_agent_latency.py --seconds {args.seconds:g} "
          f"--delays {args.delays} --i2c-us {args.i2c_us}`")
    print(f"- machine: {os.cpu_count()} CPUs, {platform.processor() or platform.machine()}, "
          f"{platform.system()} {platform.release()}; load average {os.getloadavg()[0]:.2f}")
    print()
    print("| link delay (one way) | mode | changes | cmd->odom p50 | p95 | max | tick blocked p50 | p95 | odom age at tick p50 | p95 |")
    print("|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for delay, mode, r in rows:
        age = (f"{ms(statistics.median(r['age']))} | {ms(pct(r['age'], 0.95))}" if r["age"]
               else "fresh (after blocking) | -")
        print(f"| {delay:g} ms | {mode} | {len(r['lat'])} | {ms(statistics.median(r['lat']))} | "
              f"{ms(pct(r['lat'], 0.95))} | {ms(max(r['lat']))} | {ms(statistics.median(r['block']))} | "
              f"{ms(pct(r['block'], 0.95))} | {age} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
