"""Benchmark of the controller service: control-loop timing, REST latency, mission time.

    python bench/bench_service.py [--phase-s 10] [--rates 50,200] [--clients 50]

For each control rate it starts sim_robot and the service on free loopback ports, then measures
the control loop's period (p50 / p99 / max, from the service's own ``GET /control/stats``) and
overruns in four phases of ``--phase-s`` seconds: idle, idle under ``--clients`` concurrent HTTP
clients polling ``GET /missions/{id}``, during a mission (the paper's Table 4 to (7500, 7500) at
400 mm/s), and during the mission under the same HTTP load. It also measures ``POST /missions``
latency (mission created and canceled, 20 times) and the mission's time against its lower bound
(path length / cruise speed). Prints markdown. Loopback only; stops by itself (about 2.5 min).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import httpx  # noqa: E402

from service.launch import Stack  # noqa: E402

PAPER = json.loads((ROOT / "service" / "scenarios" / "paper.json").read_text())
TABLE4 = next(s for s in PAPER["scenarios"] if s["name"] == "table-4")["map"]
START = PAPER["start"]
SPEED = 400.0


def pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    s = sorted(values)
    k = (len(s) - 1) * q / 100.0
    lo, hi = math.floor(k), math.ceil(k)
    return s[lo] + (s[hi] - s[lo]) * (k - lo)


class Load:
    """``n`` concurrent clients polling one URL as fast as they can, in a background thread."""

    def __init__(self, base: str, path: str, n: int) -> None:
        self.base, self.path, self.n = base, path, n
        self.latencies: list[float] = []
        self.errors = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)

    async def _worker(self, client: httpx.AsyncClient) -> None:
        while not self._stop.is_set():
            t0 = time.perf_counter()
            try:
                r = await client.get(self.path)
                if r.status_code != 200:
                    self.errors += 1
            except httpx.HTTPError:
                self.errors += 1
            self.latencies.append(time.perf_counter() - t0)

    async def _main(self) -> None:
        limits = httpx.Limits(max_connections=self.n, max_keepalive_connections=self.n)
        async with httpx.AsyncClient(base_url=self.base, limits=limits, timeout=10.0) as client:
            await asyncio.gather(*(self._worker(client) for _ in range(self.n)))

    def __enter__(self) -> "Load":
        self.t0 = time.monotonic()
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(15.0)
        self.duration = time.monotonic() - self.t0


def loop_stats(client: httpx.Client, window_s: float) -> dict:
    return client.get("/control/stats", params={"window_s": window_s}).json()


def phase(client: httpx.Client, name: str, seconds: float, load: Load | None = None) -> dict:
    time.sleep(seconds)
    st = loop_stats(client, seconds)
    row = {"phase": name, "ticks": st["ticks"], "p50": st["period_ms"]["p50"], "p99": st["period_ms"]["p99"],
           "max": st["period_ms"]["max"], "overruns": st["overruns"], "work_p99": st["work_ms"]["p99"],
           "work_max": st["work_ms"]["max"]}
    return row


def bench_rate(hz: float, phase_s: float, n_clients: int) -> dict:
    out: dict = {"hz": hz, "phases": []}
    with tempfile.TemporaryDirectory(prefix="bench-service-") as tmp:
        stack = Stack(pose=",".join(map(str, START)), db=os.path.join(tmp, "b.db"), prefer_defaults=False,
                      service_args=["--control-hz", str(hz)])
        with stack, httpx.Client(base_url=stack.url, timeout=10.0) as c:
            # POST /missions latency (created, then canceled at once), robot at the start
            lat = []
            for i in range(20):
                t0 = time.perf_counter()
                r = c.post("/missions", json={"map": TABLE4, "goal": {"x": 2500, "y": 7500}, "speed_mm_s": SPEED})
                lat.append(time.perf_counter() - t0)
                assert r.status_code == 201, r.text
                mid = r.json()["id"]
                for _ in range(200):
                    if c.get(f"/missions/{mid}").json()["state"] == "running":
                        break
                    time.sleep(0.01)
                c.post(f"/missions/{mid}/cancel")
            out["post_ms"] = [1e3 * v for v in lat]
            c.post("/robot/pose", json={"x": START[0], "y": START[1], "theta": START[2]})
            time.sleep(0.5)
            poll_target = f"/missions/{mid}"
            # idle, then idle under load
            out["phases"].append(phase(c, "idle", phase_s))
            with Load(stack.url, poll_target, n_clients) as load:
                out["phases"].append(phase(c, f"idle + {n_clients} HTTP clients", phase_s, load))
            out["load_idle"] = (load.latencies, load.errors, load.duration)
            # the mission: Table 4 to (7500, 7500)
            r = c.post("/missions", json={"map": TABLE4, "goal": {"x": 7500, "y": 7500}, "speed_mm_s": SPEED})
            assert r.status_code == 201, r.text
            mid = r.json()["id"]
            while c.get(f"/missions/{mid}").json()["state"] != "running":
                time.sleep(0.01)
            time.sleep(1.0)
            out["phases"].append(phase(c, "mission", phase_s))
            with Load(stack.url, f"/missions/{mid}", n_clients) as load:
                out["phases"].append(phase(c, f"mission + {n_clients} HTTP clients", phase_s, load))
            out["load_mission"] = (load.latencies, load.errors, load.duration)
            while True:
                doc = c.get(f"/missions/{mid}").json()
                if doc["state"] in ("succeeded", "failed", "canceled"):
                    break
                time.sleep(0.2)
            out["mission"] = doc
            out["totals"] = loop_stats(c, None)
    return out


def fmt(x: float, nd: int = 2) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{nd}f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--phase-s", type=float, default=10.0, help="length of each measured phase (default 10 s)")
    ap.add_argument("--rates", default="50,200", help="control rates to measure (default 50,200)")
    ap.add_argument("--clients", type=int, default=50, help="concurrent HTTP clients (default 50)")
    args = ap.parse_args(argv)
    rates = [float(r) for r in args.rates.split(",")]
    results = [bench_rate(hz, args.phase_s, args.clients) for hz in rates]

    print(f"## Control loop period ({args.phase_s:g} s per phase; `GET /control/stats?window_s=...`)\n")
    print("| rate | phase | ticks | period p50 (ms) | p99 (ms) | max (ms) | overruns | work p99 (ms) | work max (ms) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for res in results:
        for p in res["phases"]:
            print(f"| {res['hz']:g} Hz | {p['phase']} | {p['ticks']} | {fmt(p['p50'], 3)} | {fmt(p['p99'], 3)} | "
                  f"{fmt(p['max'], 3)} | {p['overruns']} | {fmt(p['work_p99'], 3)} | {fmt(p['work_max'], 3)} |")
    print("\n(overrun: a tick period above 1.5 x nominal; work: time spent inside a tick)\n")

    print(f"## HTTP under load ({args.clients} concurrent clients polling `GET /missions/{{id}}`)\n")
    print("| rate | phase | requests/s | p50 (ms) | p99 (ms) | max (ms) | errors |")
    print("|---|---|---|---|---|---|---|")
    for res in results:
        for key, name in (("load_idle", "idle"), ("load_mission", "mission")):
            lat, err, dur = res[key]
            ms = [1e3 * v for v in lat]
            print(f"| {res['hz']:g} Hz | {name} | {len(lat) / dur:.0f} | {fmt(pct(ms, 50))} | {fmt(pct(ms, 99))} | "
                  f"{fmt(max(ms) if ms else float('nan'))} | {err} |")

    print("\n## `POST /missions` latency (Table 4 map inline, 20 requests)\n")
    print("| rate | p50 (ms) | p99 (ms) | max (ms) | mean (ms) |")
    print("|---|---|---|---|---|")
    for res in results:
        v = res["post_ms"]
        print(f"| {res['hz']:g} Hz | {fmt(pct(v, 50))} | {fmt(pct(v, 99))} | {fmt(max(v))} | {fmt(statistics.mean(v))} |")

    print(f"\n## Mission time against the lower bound (Table 4, (200, 0, pi/4) to (7500, 7500), {SPEED:g} mm/s)\n")
    print("| rate | state | path length (mm) | lower bound L/v (s) | reference duration (s) | mission time (s) | "
          "ratio | final error (mm) | max lateral error (mm) | driven clearance (mm) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for res in results:
        d = res["mission"]
        p, r = d["path"], d["result"] or {}
        ratio = r.get("time_s", float("nan")) / p["lower_bound_s"] if p.get("lower_bound_s") else float("nan")
        print(f"| {res['hz']:g} Hz | {d['state']} | {fmt(p['length_mm'], 0)} | {fmt(p['lower_bound_s'])} | "
              f"{fmt(p.get('reference_duration_s'))} | {fmt(r.get('time_s'))} | {fmt(ratio, 3)} | "
              f"{fmt(r.get('final_error_mm'))} | {fmt(r.get('max_lateral_error_mm'))} | "
              f"{fmt(r.get('min_clearance_mm'))} |")
    print("\n(the lower bound ignores acceleration: the reference ramps at 300 mm/s^2 and slows on tight arcs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
