"""``python -m service.run_all`` (``make run``): sim_robot and the service in the foreground.

Uses the CONTRACT default ports when free (Zenoh 7447 for sim_robot, 7448 for the service,
REST 8000), else free ones; prints the URLs and example commands; Ctrl-C stops both. The
service keeps its database at its default place (``--db`` to change it).
"""

from __future__ import annotations

import argparse
import signal
import sys
import time


def _on_term(signum, frame):
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m service.run_all", description=__doc__.split("\n\n")[0])
    p.add_argument("--pose", default="200,0,0.785398", metavar="X,Y,THETA", help="sim_robot's initial pose")
    p.add_argument("--db", default=None, metavar="PATH", help="the service's database (default: its own)")
    p.add_argument("--quiet", action="store_true", help="do not echo the children's output")
    args, extra = p.parse_known_args(argv)

    from service.launch import Stack

    signal.signal(signal.SIGTERM, _on_term)
    stack = Stack(pose=args.pose, db=args.db, echo=not args.quiet, service_args=extra)
    try:
        with stack:
            u = stack.url
            print(f"""
Khepera IV stack running (Ctrl-C stops both):
  dashboard       {u}/
  REST API        {u}          (OpenAPI: {u}/docs)
  sim_robot       zenoh {stack.sim_endpoint}
  service         zenoh {stack.service_endpoint}

Try:
  curl -s {u}/health
  curl -s {u}/robot
  khepera-nav mission submit --map nav/data/paper.json --scenario table-4 --goal 7500,7500 \\
      --speed 400 --url {u} --follow
  curl -s -X POST {u}/missions -H 'content-type: application/json' \\
      -d '{{"map": {{"obstacles": [{{"kind": "circle", "center": [1500, 1500], "radius": 300}}]}}, "goal": {{"x": 3000, "y": 3000}}}}'
  curl -s {u}/missions
  curl -s -X POST {u}/robot/stop
  khepera-nav watch --connect {stack.service_endpoint} 'khepera/mission/state'
""", flush=True)
            while True:
                for child in (stack.sim, stack.service):
                    if child is not None and child.proc.poll() is not None:
                        print(f"{child.name} exited with {child.proc.returncode}; stopping", file=sys.stderr)
                        return 1
                time.sleep(0.5)
    except KeyboardInterrupt:
        print("\nstopping ...", flush=True)
        return 0
    except RuntimeError as exc:
        print(f"run_all: {exc}", file=sys.stderr)
        return 1
    finally:
        stack.stop()


if __name__ == "__main__":
    sys.exit(main())
