"""Fixtures shared by the test files (the helpers they use live in ``tests/support/``).

* ``robot`` / ``client``: a :class:`~service.testing.KinematicRobot` at the paper's start pose
  and the service app in-process on it (FastAPI ``TestClient``, Zenoh off), the robot seen
  connected.
* ``stack`` (module scope): the real sim_robot + the real service + an observer Zenoh session
  (:func:`tests.support.stack.sim_and_service`), one per test module. A module tunes it with
  a module-level ``STACK_OPTIONS = dict(sim_args=[...], service_args=[...], observe=...)``.
* ``sim_robot``: a real ``python -m sim_robot`` at 100 Hz on a free port (``proc.port``).
* ``browser`` (module scope): Debian's headless Chromium driven by Playwright (a missing
  browser is a failure, not a skip).

Every process a fixture starts is stopped when the fixture ends, whatever happened.

How the suite runs (``make test``, README "Testing"): a parallel pass under pytest-xdist
(``-n N --dist loadgroup -m "not serial"``), then a serial pass (``-m serial``) of the tests
marked ``@pytest.mark.serial``: the ones that assert real-time windows (control-loop periods,
overruns, stop latencies, deadman windows, publish rates, the soak), which must not share the
CPU with other tests. Under xdist every test is put in the group of its module (one worker
runs a whole module, so a module-scoped ``stack`` starts once), except the modules in
``_SHARED_GROUPS``: those that share a session fixture with side effects on the tree (the agent's
build), and the heaviest real-time missions, which run one after another. The groups go out
longest first (``_GROUP_SECONDS``), so that no minute-long group starts last. Serial tests selected together with ``-n`` are not run there (a line in the summary says
so): they run in the serial pass. Ports come from :func:`tests.support.ports.free_port`
(distinct across the workers); temporary directories are per test (``tmp_path``).
"""

from __future__ import annotations

import os

import pytest

from tests.support.procs import free_port, start_sim_robot
from tests.support.stack import START, make_app_client, sim_and_service, wait_connected

CHROMIUM = os.environ.get("KHEPERA_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]


#: modules that must run on one xdist worker: test_real_robot uses test_agent's session fixture
#: ``agent_bin`` (``make -B -C agent asan``: two workers building at once would overwrite the
#: binary the other one runs)
_SHARED_GROUPS = {"test_real_robot": "test_agent",
                  # the heaviest real-time missions (a simulator with its sensor models, the service,
                  # some a Chromium): one at a time on one worker. Two of them side by side on the 2
                  # cores starved a simulator past the service's 300 ms odometry-age limit
                  # (robot_lost) in a quiet-machine run
                  "test_dynamic_service": "realtime-missions", "test_dashboard_fixes": "realtime-missions",
                  "test_dashboard_browser": "realtime-missions", "test_dashboard_dynamic": "realtime-missions"}


#: about how long each xdist group takes (s, measured with ``--durations=0`` in a parallel pass on
#: the shared 2-core machine; only the ranking matters). xdist hands out whole groups in the
#: order they come (``--no-loadscope-reorder``, set by pytest_configure: by default xdist would sort
#: the groups by their number of tests, which sent the few-test, minute-long real-time groups
#: last and left two workers idle while the third ran them): the longest go first, the short
#: ones fill in at the end.
_GROUP_SECONDS = {
    "realtime-missions": 196, "test_optimal": 81, "test_offline_dynamic": 54, "test_arbitration": 42,
    "test_service_unit": 37, "test_security_tls": 34, "test_security": 32, "test_agent": 30,
    "test_planning_service": 28, "test_service_khepera4": 27, "test_recording": 25, "test_service_restart": 24,
    "test_strict_input_cli": 22, "test_calibrate": 19, "test_reliability_restart": 17,
    "test_strict_input_service": 16, "test_sim_world": 15, "test_sim_robot": 13, "test_cli": 13,
    "test_planning_bounds": 13, "test_domain": 11, "test_tracking": 9, "test_odometry_trust": 8,
}
#: the weight of a group missing from _GROUP_SECONDS, a test (s)
_SECONDS_A_TEST = 0.2


def _in_xdist(config) -> bool:
    return hasattr(config, "workerinput") or bool(getattr(config.option, "numprocesses", None))


def pytest_configure(config):
    # the order of the groups is ours (longest first, pytest_collection_modifyitems below), also
    # for a `pytest -n N --dist loadgroup` typed by hand
    if _in_xdist(config):
        config.option.loadscopereorder = False


@pytest.hookimpl(tryfirst=True)  # before xdist's own hook, which reads the xdist_group marks
def pytest_collection_modifyitems(config, items):
    if not _in_xdist(config):
        return
    kept, serial = [], []
    for item in items:
        (serial if item.get_closest_marker("serial") else kept).append(item)
    if serial:
        config.hook.pytest_deselected(items=serial)
        items[:] = kept
    groups = {}
    for item in items:
        marker = item.get_closest_marker("xdist_group")
        if marker is None:
            module = item.module.__name__.rsplit(".", 1)[-1] if item.module else item.nodeid.split("::")[0]
            group = _SHARED_GROUPS.get(module, module)
            item.add_marker(pytest.mark.xdist_group(group))
        else:
            group = marker.args[0] if marker.args else marker.kwargs.get("name", "default")
        groups[item.nodeid] = group
    # the longest groups first (a stable sort: the order within a group, and so each module's
    # tests and its module-scoped fixtures, stays as collected)
    counts = {}
    for g in groups.values():
        counts[g] = counts.get(g, 0) + 1
    weight = {g: _GROUP_SECONDS.get(g, _SECONDS_A_TEST * n) for g, n in counts.items()}
    items.sort(key=lambda item: -weight[groups[item.nodeid]])


def pytest_terminal_summary(terminalreporter, config):
    if _in_xdist(config) and not hasattr(config, "workerinput"):
        marked = config.getoption("markexpr", "") or ""
        if "serial" not in marked:
            terminalreporter.write_line(
                "note: tests marked serial do not run under -n (they assert real-time windows); "
                "run them alone with `pytest -m serial` (make test runs both passes)", yellow=True)


@pytest.fixture
def robot():
    """A kinematic robot (in-process backend) at the paper's start pose (mm, rad)."""
    from service.testing import KinematicRobot

    r = KinematicRobot(pose=START)
    yield r
    r.close()


@pytest.fixture
def client(tmp_path, robot):
    """The service app on ``robot`` (database in ``tmp_path``, 100 Hz control, Zenoh off),
    started and seeing the robot connected."""
    with make_app_client(tmp_path, robot) as c:
        wait_connected(c)
        yield c


@pytest.fixture(scope="module")
def stack(request, tmp_path_factory):
    """sim_robot + the service + an observer for the whole module; options from the module's
    ``STACK_OPTIONS`` (keyword arguments of :func:`tests.support.stack.sim_and_service`)."""
    options = dict(getattr(request.module, "STACK_OPTIONS", {}))
    name = request.module.__name__.rsplit(".", 1)[-1].removeprefix("test_")
    with sim_and_service(tmp_path_factory.mktemp(name), **options) as s:
        yield s


@pytest.fixture
def sim_robot():
    """A running sim_robot publishing at 100 Hz on a free loopback port (``proc.port``)."""
    port = free_port()
    with start_sim_robot(port, ["--rate", "100"]) as proc:
        proc.port = port
        yield proc


@pytest.fixture(scope="module")
def browser():
    """Debian's headless Chromium under Playwright (Playwright never downloads a browser here)."""
    if not (os.path.isfile(CHROMIUM) and os.access(CHROMIUM, os.X_OK)):
        pytest.fail(f"the dashboard's browser test needs Chromium at {CHROMIUM}: install it with "
                    "`sudo apt-get install chromium` (Debian/Ubuntu), or point KHEPERA_CHROMIUM at a Chromium binary",
                    pytrace=False)
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.fail("the dashboard's browser test needs the playwright package: pip install -e '.[dev]'",
                    pytrace=False)
    with sync_playwright() as pw:  # stops its driver process on the way out, whatever happened
        b = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture
def agent():
    """The fake robot agent (tests/support/fake_agent.py) on a free TCP port, closed after the test."""
    from tests.support.fake_agent import FakeAgent

    a = FakeAgent().start()
    try:
        yield a
    finally:
        a.close()
