"""Property-based run of the service's OpenAPI schema (issue 5): schemathesis generates requests
for every operation of ``/openapi.json`` (schema examples, the coverage phase's boundary and
invalid values, then random fuzzing), sends them to the live service (sim_robot connected)
and checks that no answer is a server error (``not_a_server_error``) and that every answer
matches the schema declared for its status (``response_schema_conformance``).

Bounded for CI: ``--max-examples`` per operation, 20 by default (881 requests in about 13 s;
at 50, 1361 requests in 28 s: only the fuzzing phase grows with it, the examples and coverage
phases make most of the requests; ``KHEPERA_SCHEMA_EXAMPLES=50`` for that deeper run), and a fixed seed. Nothing is excluded: the
generated requests may start missions, stop the robot or move its pose; the test only asks that
the service stays correct (and checks it still drives a mission afterwards). Not run: the
stateful phase (the schema declares no links between operations; ids of existing missions and
maps are exercised by the bad-input table of ``test_reliability_input.py`` and the end-to-end
tests).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import time

import pytest

from tests.support.stack import (
    OPEN_MAP,
    figure,
    sim_and_service,
    wait_connected,
    wait_terminal,
)

pytestmark = [pytest.mark.integration, pytest.mark.timeout(150), pytest.mark.serial]  # a load generator

MAX_EXAMPLES = int(os.environ.get("KHEPERA_SCHEMA_EXAMPLES", "20"))
SEED = 5


def _schemathesis() -> list[str]:
    exe = shutil.which("schemathesis", path=os.path.dirname(sys.executable))
    assert exe, "schemathesis is not installed: pip install -e '.[dev]'"
    return [exe]


def test_openapi_schema_property_based(tmp_path):
    with sim_and_service(tmp_path, observe=("sim",)) as st:
        cmd = [*_schemathesis(), "run", f"{st.url}/openapi.json",
               "--checks", "not_a_server_error,response_schema_conformance",
               "--phases", "examples,coverage,fuzzing", "--max-examples", str(MAX_EXAMPLES), "--seed", str(SEED),
               "--workers", "2", "--request-timeout", "20", "--no-color", "--suppress-health-check", "all",
               "--generation-database", "none", "--report", "junit", "--report-dir", str(tmp_path / "report")]
        t0 = time.monotonic()
        out = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=120, cwd=tmp_path,
                             env={**os.environ, "SCHEMATHESIS_TELEMETRY": "false", "NO_COLOR": "1"})
        elapsed = time.monotonic() - t0
        text = out.stdout + out.stderr
        (tmp_path / "schemathesis.txt").write_text(text)
        m = re.search(r"(\d+) generated", text)
        generated = int(m.group(1)) if m else 0
        ops = re.search(r"Tested:\s*(\d+)", text)
        figure("schemathesis_test_cases", generated, "requests",
               note=f"{ops.group(1) if ops else '?'} operations, max {MAX_EXAMPLES} examples each, seed {SEED}, "
                    f"{elapsed:.0f} s")
        assert out.returncode == 0, text[-6000:]
        assert generated >= 200 and ops and int(ops.group(1)) >= 18, text[-3000:]
        # the service came through it whole: healthy, and it still drives a mission
        assert st.client.get("/health").json()["status"] == "ok"
        st.client.post("/robot/stop")
        wait_connected(st.client)
        st.set_sim_pose()
        r = st.client.post("/missions", json={"map": OPEN_MAP, "goal": [900, 700], "speed_mm_s": 400})
        assert r.status_code == 201, r.text
        assert wait_terminal(st.client, r.json()["id"], 30)["state"] == "succeeded"
