"""``khepera-nav`` as a user runs it: real subprocesses, exit codes, one-line messages."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from nav.scenarios import scenario


def run(*args, stdin: str | None = None, timeout: float = 60):
    return subprocess.run([sys.executable, "-m", "nav", *args], input=stdin, capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture
def table4(tmp_path):
    p = tmp_path / "table4.json"
    p.write_text(json.dumps(scenario("table-4").map_doc))
    return str(p)


def test_plan_ok_prints_a_path_document(table4):
    r = run("plan", "--map", table4, "--start", "200,0,0.785", "--goal", "7500,7500", "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    for key in ("planner", "status", "reason", "start", "goal", "length_mm", "min_clearance_mm", "plan_time_ms",
                "turning_points", "danger_circles", "free_segments", "segments", "polyline"):
        assert key in doc
    assert doc["status"] == "ok" and doc["planner"] == "auto"
    assert doc["polyline"][0] == [200.0, 0.0] and doc["polyline"][-1] == [7500.0, 7500.0]


@pytest.mark.parametrize("planner", ["turning_point", "free_segments", "optimal"])
def test_plan_each_planner(table4, planner):
    r = run("plan", "--map", table4, "--start", "200,0", "--goal", "2500,7500", "--planner", planner, "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["planner"] == planner


def _one_line_error(r, code):
    assert r.returncode == code, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_unreadable_file_exit_2(tmp_path):
    _one_line_error(run("plan", "--map", str(tmp_path / "nope.json"), "--start", "0,0", "--goal", "1,1"), 2)


def test_not_json_exit_2(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text("{not json")
    _one_line_error(run("plan", "--map", str(p), "--start", "0,0", "--goal", "1,1"), 2)


def test_invalid_map_names_the_obstacle(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text(json.dumps({"obstacles": [{"id": "rock", "kind": "circle", "center": [0, 0], "radius": -3}]}))
    r = run("plan", "--map", str(p), "--start", "500,0", "--goal", "900,900")
    _one_line_error(r, 2)
    assert "rock" in r.stderr and "radius" in r.stderr


def test_self_intersecting_polygon_refused(tmp_path):
    p = tmp_path / "bow.json"
    p.write_text(json.dumps({"obstacles": [{"id": "bow", "kind": "polygon", "points": [[0, 0], [10, 10], [10, 0], [0, 10]]}]}))
    r = run("plan", "--map", str(p), "--start", "500,0", "--goal", "900,900")
    _one_line_error(r, 2)
    assert "bow" in r.stderr


def test_bad_numbers_exit_2(table4):
    _one_line_error(run("plan", "--map", table4, "--start", "nan,0", "--goal", "1,1"), 2)
    _one_line_error(run("plan", "--map", table4, "--start", "0", "--goal", "1,1"), 2)


def test_goal_in_obstacle_exit_3(table4):
    r = run("plan", "--map", table4, "--start", "200,0", "--goal", "5500,1000", "--json")
    assert r.returncode == 3
    doc = json.loads(r.stdout)
    assert doc["status"] == "no_path" and doc["reason"] == "goal_in_obstacle"
    assert "Traceback" not in r.stderr


def test_start_in_collision_exit_3(table4):
    r = run("plan", "--map", table4, "--start", "5500,1000", "--goal", "200,0", "--json")
    assert r.returncode == 3
    assert json.loads(r.stdout)["reason"] == "start_in_collision"


def test_plan_batch_bad_line_does_not_stop_the_rest(tmp_path):
    m = scenario("table-1").map_doc
    lines = [
        json.dumps({"map": m, "start": [200, 0, 0.78], "goal": [3000, 3000]}),
        "{broken",
        json.dumps({"map": m, "start": [200, 0], "goal": [3000, 3000], "planner": "nope"}),
        json.dumps({"map": {"obstacles": [{"kind": "blob"}]}, "start": [0, 0], "goal": [1, 1]}),
        json.dumps({"map": m, "start": [200, 0], "goal": [3000, 3000], "planner": "turning_point", "margin_mm": 0}),
    ]
    f = tmp_path / "req.jsonl"
    f.write_text("\n".join(lines) + "\n")
    r = run("plan-batch", str(f))
    assert r.returncode == 0, r.stderr
    out = [json.loads(x) for x in r.stdout.splitlines()]
    assert [o["status"] for o in out] == ["ok", "error", "error", "error", "ok"]
    assert "line 2" in out[1]["reason"] and "nope" in out[2]["reason"] and "blob" in out[3]["reason"]


def test_simulate_reaches_the_goal_and_plots(table4, tmp_path):
    png = tmp_path / "sim.png"
    r = run("simulate", "--map", table4, "--start", "200,0,0.785398", "--goal", "7500,7500", "--json",
            "--plot", str(png), "--speed", "400", timeout=120)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    for key in ("path", "reached", "time_s", "final_error_mm", "max_lateral_error_mm", "rms_lateral_error_mm",
                "min_clearance_mm"):
        assert key in doc
    assert doc["reached"] is True
    assert doc["final_error_mm"] < 10
    assert doc["min_clearance_mm"] >= 0
    assert png.stat().st_size > 10_000
