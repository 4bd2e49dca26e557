"""Offline runs in dynamic worlds (sim_robot/offline.py), ``khepera-nav simulate --world`` and the
dynamic-worlds benchmark's generator and smoke run. Real simulator physics and sensors, the real
mission pipeline, on a simulated clock (no processes but the CLI's)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from nav.scenarios import load_map_choice
from nav.world import Map
from sim_robot.offline import (BraitenbergDriver, OfflineConfig, known_nothing, plot_offline, run_offline,
                               static_world)
from sim_robot.world import World, example_world_path, load_world

ROOT = Path(__file__).resolve().parents[1]


def _table1():
    choice = load_map_choice(None, "table-1")
    return load_world(example_world_path("table1-unknown-box")), Map.from_dict(choice.map_doc), choice


def _one_box_world(y_box: float = 30.0) -> World:
    return World.from_dict({
        "name": "one-box", "bounds": {"xmin": -500, "ymin": -1000, "xmax": 2500, "ymax": 1000},
        "obstacles": [{"id": "box", "kind": "circle", "center": [1000, y_box], "radius": 150}], "movers": []})


def test_blind_pipeline_drives_into_the_unknown_box_and_the_result_says_contact():
    world, known, choice = _table1()
    res = run_offline(world, choice.start, choice.goals[0], "blind", known)
    d = res.to_dict()
    assert d["contacts"] >= 1 and d["contacts_total"] >= d["contacts"]
    assert any(c["with"] == "box" and c["robot_speed_toward_mm_s"] > 0 for c in d["contact_events"])
    assert d["state"] == "failed" and d["error"]["code"] == "contact"
    # it knew the box's neighbours (the Table 1 map), so the plan itself was clear of them
    assert d["known_map_clearance_mm"] > 0
    # the physics never lets the body into the box
    assert res.min_clearance_mm >= -1e-6


def test_the_same_world_and_plan_with_the_box_known_succeed_without_contact():
    world, _, choice = _table1()
    res = run_offline(world, choice.start, choice.goals[0], "blind", world.map)
    assert res.succeeded and res.contacts_total == 0 and res.reached
    assert res.truth_final_error_mm < 25.0


@pytest.mark.parametrize("driver", ["blind", "braitenberg", "full"])
def test_offline_runs_are_deterministic_for_a_world_and_seed(driver):
    world = load_world(example_world_path("corridor-person"))
    cfg = OfflineConfig(seed=3, max_time_s=20.0)
    runs = [run_offline(world, (300, 600, 0), (5700, 600), driver, None, cfg) for _ in range(2)]
    a, b = (r.to_dict() for r in runs)
    for d in (a, b):  # measured on the wall clock (a replan's latency includes its planning time)
        d.pop("wall_time_s"), d.pop("replan_latency_ms")
    assert a == b
    assert runs[0].track == runs[1].track and runs[0].movers == runs[1].movers


def test_contacts_with_a_mover_are_counted_with_the_speed_toward_it():
    world = load_world(example_world_path("corridor-person"))
    res = run_offline(world, (300, 600, 0), (5700, 600), "blind")
    person = [c for c in res.contact_events if c["with"] == "person"]
    assert person and res.contacts == sum(1 for c in res.contact_events if c["robot_speed_toward_mm_s"] > 0)
    assert res.outcome.state == "failed"
    # the robot knew nothing but the bounds
    assert res.known_map.obstacles == () and res.known_map.bounds == world.map.bounds


def test_braitenberg_goes_round_a_box_it_was_not_told_about():
    world = _one_box_world()
    blind = run_offline(world, (0, 0, 0), (2000, 0), "blind")
    assert blind.contacts >= 1 and not blind.succeeded
    res = run_offline(world, (0, 0, 0), (2000, 0), BraitenbergDriver())
    assert res.succeeded, res.to_dict()
    assert res.contacts_total == 0 and res.min_clearance_mm > 0
    assert res.reached and res.truth_final_error_mm < 25.0
    # it went round: some of the driven path is well off the straight line
    assert max(abs(y) for _, _, y in res.track) > 150.0


def test_the_full_driver_reports_whether_it_had_perception(tmp_path):
    world = _one_box_world()
    res = run_offline(world, (0, 0, 0), (2000, 0), "full", cfg=OfflineConfig(max_time_s=30.0))
    d = res.to_dict()
    assert isinstance(d["perception"], bool)
    for key in ("contacts", "replans", "blocked_s", "replan_latency_ms", "reached", "time_s", "final_error_mm"):
        assert key in d
    if not d["perception"]:  # the pipeline without sensor inputs drives like the blind one
        assert d["contacts"] >= 1 and d["state"] == "failed"
    out = plot_offline(res, str(tmp_path / "run.png"))
    assert Path(out).stat().st_size > 10_000


def test_the_movers_are_stepped_and_recorded():
    world = load_world(example_world_path("corridor-person"))
    res = run_offline(world, (300, 600, 0), (1300, 600), "blind", None, OfflineConfig(max_time_s=15.0))
    tr = res.movers["person"]
    xs = [x for _, x, _, _ in tr]
    assert max(xs) - min(xs) > 500.0  # it walked (250 mm/s after a 2 s delay)
    assert static_world(world).movers == () and known_nothing(world).obstacles == ()


# -- the command line -------------------------------------------------------------------------------


def _cli(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cli", "simulate", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def test_cli_simulate_world_prints_the_mission_result_and_exits_3_on_contact(tmp_path):
    png = tmp_path / "run.png"
    p = _cli("--world", str(example_world_path("table1-unknown-box")), "--scenario", "table-1", "--driver", "blind",
             "--json", "--plot", str(png))
    assert p.returncode == 3, p.stderr
    doc = json.loads(p.stdout)
    for key in ("state", "error", "reached", "time_s", "final_error_mm", "contacts", "contacts_total", "replans",
                "blocked_s", "replan_latency_ms", "min_clearance_mm", "path", "driver", "perception"):
        assert key in doc, key
    assert doc["contacts"] >= 1 and doc["state"] == "failed" and doc["error"]["code"] == "contact"
    assert doc["path"]["status"] == "ok"
    assert png.stat().st_size > 10_000
    assert "Traceback" not in p.stderr


def test_cli_simulate_world_exit_0_when_the_run_succeeds(tmp_path):
    world = tmp_path / "w.json"
    world.write_text(json.dumps(_one_box_world().to_dict()))
    known = tmp_path / "m.json"
    known.write_text(json.dumps(_one_box_world().map.to_dict()))
    p = _cli("--world", str(world), "--map", str(known), "--start", "0,0,0", "--goal", "2000,0")
    assert p.returncode == 0, p.stdout + p.stderr
    doc = json.loads(p.stdout)
    assert doc["state"] == "succeeded" and doc["contacts"] == 0 and doc["reached"]
    p = _cli("--world", str(world), "--start", "0,0,0", "--goal", "2000,0", "--driver", "braitenberg")
    assert p.returncode == 0, p.stdout + p.stderr


def test_cli_simulate_world_refuses_bad_input_with_one_line(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"name": "b", "bounds": {"xmin": 0, "ymin": 0, "xmax": 1000, "ymax": 1000},
                               "obstacles": [], "movers": [{"id": "ghost", "radius": 150,
                                                            "path": [[500, 500], [1200, 500]], "speed_mm_s": 100}]}))
    p = _cli("--world", str(bad), "--start", "100,100,0", "--goal", "900,900")
    assert p.returncode == 2 and "ghost" in p.stderr and "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
    ok = str(example_world_path("corridor-person"))
    for args, word in ((["--start", "300,600"], "--start"), (["--start", "300,600,0"], "--goal"),
                       (["--start", "300,600,0", "--goal", "99999,600"], "outside"),
                       (["--start", "300,600,0", "--goal", "5700,600", "--max-time-s", "-1"], "--max-time-s")):
        p = _cli("--world", ok, *args)
        assert p.returncode == 2 and word in p.stderr, (args, p.stderr)
    p = _cli("--world", str(tmp_path / "missing.json"), "--start", "0,0,0", "--goal", "1,1")
    assert p.returncode == 2 and "cannot read" in p.stderr
    # the world-only flags without --world
    p = _cli("--scenario", "table-1", "--driver", "braitenberg")
    assert p.returncode == 2 and "--world" in p.stderr


# -- the benchmark's generator and a smoke run ---------------------------------------------------------


def test_dynamic_world_generator_is_deterministic_and_valid():
    sys.path.insert(0, str(ROOT))
    from bench.dynamic_worlds import make_case

    seen_layouts = set()
    for seed in range(6):
        a, b = make_case(seed), make_case(seed)
        assert a.world.to_dict() == b.world.to_dict() and a.start == b.start and a.goal == b.goal
        World.from_dict(a.world.to_dict())  # validates: movers inside the bounds, not starting in obstacles
        assert 1 <= len(a.world.movers) <= 10
        known_ids = {o.id for o in a.known.obstacles}
        unknown = [o for o in a.world.map.obstacles if o.id not in known_ids]
        assert unknown, "every world has obstacles the robot does not know"
        seen_layouts.add(a.layout)
    assert seen_layouts == {"open", "door", "corridor"}


def test_bench_dynamic_smoke_three_worlds():
    p = subprocess.run([sys.executable, "bench/bench_dynamic.py", "--worlds", "3", "--jobs", "1"],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    for pol in ("blind", "braitenberg", "full"):
        assert f"| {pol} |" in p.stdout
    assert "3 worlds" in p.stdout and "Reference" in p.stdout


def test_the_agreement_world_succeeds_offline_within_the_benchmarks_time_limit():
    """tests/test_dynamic_agreement.py's world with the person starting 14.106 s into the mission
    (as a service run measured it), seed 5: perception gives the static box a false velocity
    (its returns drift as the robot drives round it), the path flips from side to side (45
    replans), and the robot gets through at 76.8 s, past the harness default 2 T + 30 s (72.5 s:
    failed goal_not_reached) but within the benchmark's 3 T + 60 s, which the agreement test uses
    (the service has no overall limit)."""
    from dataclasses import replace

    from tests.test_dynamic_agreement import GOAL, MARGIN_MM, START, TOLERANCE_MM, _known, _world

    doc = _world(14.106)
    world, known = World.from_dict(doc), Map.from_dict(_known(doc))
    cfg = OfflineConfig(margin_mm=MARGIN_MM, tolerance_mm=TOLERANCE_MM, seed=5)
    from nav.mission import mission_reference
    from nav.tracking.reference import plan_backing_out

    move, plan, _ = plan_backing_out(known, START[:2], GOAL, cfg.planner, margin_mm=MARGIN_MM)
    T = mission_reference(plan.segments, START, cfg.speed_mm_s, cfg.accel_mm_s2, TOLERANCE_MM,
                          back_out=move).duration_s  # the first reference's duration (21.2 s)
    res = run_offline(world, START, GOAL, "full", known, replace(cfg, max_time_s=3.0 * T + 60.0), record=False)
    assert (res.outcome.state, res.outcome.code) == ("succeeded", None), res.outcome
    assert res.contacts_total == 0
