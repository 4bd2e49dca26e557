"""Reproduce the figures of docs/reliability.md: runs the reliability and security tests with
``pytest -s`` and prints every ``FIGURE name = value unit (note)`` line they print, as a
Markdown table (and the pass/fail summary).

    .venv/bin/python bench/reliability_figures.py            # all of them (about 2 minutes)
    .venv/bin/python bench/reliability_figures.py -k faults  # a subset (pytest -k)

Exit code: pytest's.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TESTS = ["tests/test_reliability_faults.py", "tests/test_reliability_restart.py", "tests/test_reliability_input.py",
         "tests/test_reliability_schema.py", "tests/test_reliability_fuzz.py", "tests/test_reliability_soak.py",
         "tests/test_security.py", "tests/test_security_tls.py"]
FIGURE = re.compile(r"^FIGURE (\S+) = (\S+) (\S+)(?: \((.*)\))?$")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-k", default=None, help="pytest -k expression")
    args = ap.parse_args(argv)
    cmd = [sys.executable, "-m", "pytest", "-q", "-s", "-p", "no:cacheprovider", *TESTS]
    if args.k:
        cmd += ["-k", args.k]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    rows = [m.groups() for m in map(FIGURE.match, proc.stdout.splitlines()) if m]
    print("| figure | value | note |\n|---|---|---|")
    for name, value, unit, note in rows:
        print(f"| `{name}` | {value} {unit} | {note or ''} |")
    tail = [line for line in proc.stdout.splitlines() if re.search(r"\d+ (passed|failed)", line)]
    print(f"\n{tail[-1] if tail else proc.stdout[-2000:]}")
    if proc.returncode:
        print(proc.stdout[-5000:], proc.stderr[-2000:], sep="\n", file=sys.stderr)
    return proc.returncode


if __name__ == "__main__":
    sys.exit(main())
