"""``python -m sim_robot`` / ``khepera-sim``: the simulated Khepera IV as a Zenoh process.

Prints one line on stdout when ready, e.g.
``sim_robot ready: zenoh listen tcp/127.0.0.1:7447 prefix khepera``; stops cleanly (exit 0) on
SIGINT or SIGTERM. Exit 2 for bad flags, 1 when Zenoh cannot start (e.g. port in use).
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading

from hal.keys import Keys
from hal.zenoh_config import add_zenoh_args, config_from_args

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2
        self.exit(2, f"{self.prog}: error: {message}\n")


def _pose(text: str) -> tuple[float, float, float]:
    parts = [p.strip() for p in text.split(",")]
    if len(parts) not in (2, 3):
        raise argparse.ArgumentTypeError(f"expected X,Y[,THETA], got {text!r}")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers X,Y[,THETA], got {text!r}") from None
    if not all(math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"pose must be finite, got {text!r}")
    return (vals[0], vals[1], vals[2] if len(vals) == 3 else 0.0)


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (v > 0.0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def _non_negative(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (v >= 0.0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return v


def _port(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, got {text!r}") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"port out of range: {v}")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="khepera-sim", description="Simulated Khepera IV (Zenoh peer); also run as python -m sim_robot.",
                epilog=f"Zenoh: listens on {DEFAULT_LISTEN} by default (when none of --listen, --connect, "
                       "--zenoh-config is given); the service (khepera-service) connects there by default and "
                       "listens on tcp/127.0.0.1:7448. Multicast scouting is off.")
    p.add_argument("--pose", type=_pose, default=(0.0, 0.0, 0.0), metavar="X,Y,THETA",
                   help="initial pose, mm,mm,rad (default 0,0,0)")
    p.add_argument("--rate", type=_positive, default=50.0, metavar="HZ",
                   help="odometry publication rate (default 50)")
    p.add_argument("--physics-hz", type=_positive, default=200.0, metavar="HZ",
                   help="physics integration rate (default 200)")
    p.add_argument("--proximity-hz", type=_non_negative, default=10.0, metavar="HZ",
                   help="IR proximity publication rate, 0 = off (default 10)")
    p.add_argument("--deadman-ms", type=_non_negative, default=250.0, metavar="MS",
                   help="stop the wheels after this long without a command, 0 = never (default 250)")
    p.add_argument("--noise-seed", type=int, default=None, metavar="N",
                   help="seed of the slip and sensor noise (sensor noise uses 0 without it)")
    p.add_argument("--slip-std", type=_non_negative, default=0.0, metavar="S",
                   help="wheel slip: std of the relative ground-speed loss per step (default 0)")
    p.add_argument("--max-wheel-speed", type=_positive, default=None, metavar="MM_S",
                   help="per-wheel speed limit (default 1000)")
    p.add_argument("--max-accel", type=_positive, default=None, metavar="MM_S2",
                   help="per-wheel acceleration limit (default 1000)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--world", default=None, metavar="FILE",
                       help="World document: true obstacles and movers (docs/simulator.md); the robot's "
                       "body cannot enter them and its IR and ultrasonic sensors see them")
    where.add_argument("--map", default=None, metavar="FILE",
                       help="Map document: the same as a world without movers")
    p.add_argument("--ultrasonic-hz", type=_non_negative, default=10.0, metavar="HZ",
                   help="ultrasonic publication rate (all 5 sensors each time), 0 = off (default 10)")
    p.add_argument("--no-zenoh-sensors", action="store_true",
                   help="do not publish {prefix}/sensors/proximity and {prefix}/sensors/ultrasonic on Zenoh "
                   "(for a backend that reads them through the line protocol and publishes them itself)")
    p.add_argument("--world-hz", type=_positive, default=25.0, metavar="HZ",
                   help="rate of the truth on {prefix}/sim/world (default 25)")
    p.add_argument("--protocol-port", type=_port, default=0, metavar="PORT",
                   help="also serve the robot's TCP line protocol on this port (0 = off)")
    p.add_argument("--protocol", choices=("agent", "kh4server", "rev1"), default="agent",
                   help="dialect of the line-protocol server: agent (our agent's revision 2, default: deadman, "
                   "ownership, streaming), kh4server (K-Team's stock server: no deadman, no ownership) or rev1 "
                   "(our agent's revision 1: deadman, ownership, no streaming, no ultrasonic)")
    p.add_argument("--protocol-host", default="127.0.0.1", metavar="HOST",
                   help="address of the line-protocol server (default 127.0.0.1)")
    p.add_argument("--zenoh-odom", action="store_true",
                   help="with --protocol-port, publish {prefix}/odom on Zenoh too (default: not, like a real "
                   "robot behind its agent; the service driving it publishes the odometry)")
    add_zenoh_args(p, tls_role="robot")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    ns = parser.parse_args(argv)

    import zenoh

    from sim_robot.node import SimNode
    from sim_robot.sim import Simulator

    try:
        keys = Keys(ns.prefix)
    except ValueError as exc:
        parser.error(str(exc))
    try:
        conf = config_from_args(ns, default_listen=[DEFAULT_LISTEN])
    except ValueError as exc:
        parser.error(str(exc))
    from nav.world import MapError
    from sim_robot.world import load_world

    world = None
    if ns.world or ns.map:
        what, path = ("world", ns.world) if ns.world else ("map", ns.map)
        try:
            world = load_world(path)
        except OSError as exc:
            parser.error(f"cannot read {what} {path}: {exc.strerror or exc}")
        except MapError as exc:
            parser.error(f"invalid {what} {path}: {exc}")
        if ns.map and world.movers:
            parser.error(f"--map {path} has movers: pass it with --world")
    try:
        sim = Simulator(
            pose=ns.pose,
            physics_hz=ns.physics_hz,
            max_wheel_speed_mm_s=ns.max_wheel_speed,
            max_accel_mm_s2=ns.max_accel,
            deadman_s=ns.deadman_ms / 1000.0,
            slip_std=ns.slip_std,
            noise_seed=ns.noise_seed,
            world=world,
        )
    except ValueError as exc:
        parser.error(str(exc))

    protocol_server = None
    if ns.protocol_port:
        try:
            from sim_robot import protocol_server as _ps
        except ImportError as exc:
            parser.error(f"--protocol-port needs sim_robot.protocol_server ({exc})")

    stop = threading.Event()

    def _on_signal(signum, _frame) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    zenoh.try_init_log_from_env()

    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        msg = str(exc).split(" at /")[0]
        print(f"sim_robot: error: cannot start zenoh: {msg}", file=sys.stderr, flush=True)
        return 1
    try:
        node = SimNode(sim, session, keys, rate_hz=ns.rate, physics_hz=ns.physics_hz,
                       proximity_hz=ns.proximity_hz, ultrasonic_hz=ns.ultrasonic_hz, world_hz=ns.world_hz,
                       publish_odom=not ns.protocol_port or ns.zenoh_odom,
                       publish_sensors=not ns.no_zenoh_sensors)
        node.start()
        try:
            if ns.protocol_port:
                try:
                    protocol_server = _ps.serve_in_thread(sim, ns.protocol_host, ns.protocol_port,
                                                          arbiter=node.arbiter, dialect=ns.protocol)
                except OSError as exc:
                    print(f"sim_robot: error: cannot serve the line protocol on "
                          f"{ns.protocol_host}:{ns.protocol_port}: {exc.strerror or exc}",
                          file=sys.stderr, flush=True)
                    return 1
            endpoints = json.loads(conf.get_json("listen/endpoints")) or []
            connects = json.loads(conf.get_json("connect/endpoints")) or []
            parts = []
            if isinstance(endpoints, list) and endpoints:
                parts.append("zenoh listen " + ",".join(endpoints))
            if isinstance(connects, list) and connects:
                parts.append("zenoh connect " + ",".join(connects))
            if not parts:
                parts.append("zenoh")
            parts.append(f"prefix {keys.prefix}")
            if world is not None:
                parts.append(f"world {world.name!r} ({len(world.map.obstacles)} obstacles, "
                             f"{len(world.movers)} movers)")
            if protocol_server is not None:
                port = getattr(protocol_server, "port", ns.protocol_port)
                parts.append(f"protocol tcp {ns.protocol_host}:{port} ({ns.protocol})")
                if not node.publish_odom:
                    parts.append("(no zenoh odom)")
            print("sim_robot ready: " + " ".join(parts), flush=True)
            while not stop.wait(0.1):
                pass
        finally:
            if protocol_server is not None:
                try:
                    protocol_server.close()
                except Exception as exc:  # noqa: BLE001
                    print(f"sim_robot: protocol server close failed: {exc!r}", file=sys.stderr)
            node.stop()
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
