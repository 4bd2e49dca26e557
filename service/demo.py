"""``python -m service.demo`` (``make demo``): the whole stack on one machine, in under a minute.

Starts the simulated robot (``sim_robot --pose 200,0,0.785398``) and the controller service on
loopback (the CONTRACT default ports when free, else free ones), sends the paper's Table 4
mission to (7500, 7500) over REST (the map comes from the paper's scenarios, shipped as
``nav/data/paper.json``), follows it with a progress bar, prints the summary, writes
the report plot (``out/demo-report.png``) and stops both processes, also on Ctrl-C or failure.
Exit 0 when the mission succeeded, 3 when it did not, 1 when the stack could not start.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import tempfile
from importlib import resources


def paper_scenarios() -> dict:
    """The paper's scenarios (Tables 1 to 5), as shipped inside the package."""
    with resources.files("nav").joinpath("data/paper.json").open("r", encoding="utf-8") as fh:
        return json.load(fh)


def scenario(name: str) -> dict:
    for s in paper_scenarios()["scenarios"]:
        if s["name"] == name:
            return s
    raise KeyError(name)


def _on_term(signum, frame):  # SIGTERM behaves like Ctrl-C: clean up and leave
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m service.demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default="table-4", help="paper scenario (default table-4)")
    p.add_argument("--goal", default="7500,7500", metavar="X,Y", help="goal in mm (default 7500,7500)")
    p.add_argument("--speed", type=float, default=400.0, metavar="MM_S", help="cruise speed (default 400)")
    p.add_argument("--out", default=os.path.join("out", "demo-report.png"), metavar="PNG",
                   help="report plot (default out/demo-report.png)")
    p.add_argument("--verbose", action="store_true", help="echo the children's output")
    args = p.parse_args(argv)

    import httpx
    from rich.console import Console

    from service.client import ClientError, fetch_report, follow, print_summary, request, write_report
    from service.launch import Stack

    console = Console()
    signal.signal(signal.SIGTERM, _on_term)
    try:
        sc = scenario(args.scenario)
    except KeyError:
        names = [s["name"] for s in paper_scenarios()["scenarios"]]
        p.error(f"unknown scenario {args.scenario!r} ({', '.join(names)})")
    gx, gy = (float(v) for v in args.goal.split(","))
    start = paper_scenarios()["start"]
    pose = ",".join(f"{v:.6f}" for v in start)
    with tempfile.TemporaryDirectory(prefix="khepera-demo-") as tmp:
        stack = Stack(pose=pose, db=os.path.join(tmp, "demo.db"), echo=args.verbose)
        try:
            console.print(f"[bold]Starting[/] sim_robot (pose {pose}) on zenoh {stack.sim_endpoint} and the "
                          f"service on {stack.url} ...")
            with stack:
                console.print(f"service ready: {stack.url} (API docs {stack.url}/docs), zenoh "
                              f"{stack.service_endpoint}; robot connected")
                token = os.environ.get("KHEPERA_API_TOKEN")  # the service inherits it too
                auth = {"Authorization": f"Bearer {token}"} if token else None
                with httpx.Client(base_url=stack.url, timeout=10.0, headers=auth) as client:
                    body = {"map": sc["map"], "goal": {"x": gx, "y": gy}, "speed_mm_s": args.speed}
                    doc = request(client, "POST", "/missions", json=body)
                    console.print(f"mission {doc['id']}: {sc['map'].get('name', args.scenario)} from "
                                  f"({start[0]:g}, {start[1]:g}) to ({gx:g}, {gy:g}) at {args.speed:g} mm/s")
                    final = follow(client, doc["id"], console=console, timeout_s=300.0)
                    print_summary(final, console)
                    out = write_report(*fetch_report(client, doc["id"]), args.out)
                    console.print(f"report plot: {out}")
        except KeyboardInterrupt:
            console.print("interrupted: stopping sim_robot and the service")
            return 130
        except (ClientError, RuntimeError, httpx.HTTPError) as exc:
            console.print(f"[red]demo failed:[/] {exc}")
            return 1
    return 0 if final["state"] == "succeeded" else 3


if __name__ == "__main__":
    sys.exit(main())
