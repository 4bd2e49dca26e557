"""The dashboard's newcomer fixes (issue 9) in a real browser, Debian's headless Chromium driven by
Playwright, against the real service driving the real sim_robot on free loopback ports:

* a pasted map that is not a Map document (``"centre"``, an unknown field) is refused with the
  service's own message next to the paste control; the page keeps working, the previous map
  stays drawn, nothing throws;
* a mission started over HTTP (curl, the CLI) is drawn with its map (obstacle count on the page)
  and the view fits it, also in a page opened while it runs;
* "Robot to start" puts the simulated robot at the scenarios' start pose (``POST /robot/pose``),
  and shows the service's 409 next to the button while a mission runs;
* error messages sit next to the control that caused them, on screen at 1280x720;
* Pause / Resume / Cancel fully inside their card at 1280x720, 1400x900 and 1920x1080;
* the trail is drawn in its own colour (not the safe free segments' green) and is in the legend;
* alarms and "pose unknown" from ``GET /robot`` (fields that other branches add): this one test
  feeds the page a ``GET /robot`` answer through Playwright's request interception (the page's
  own input); the pose it then sets goes to the real service.

Chromium logs every HTTP answer >= 400 to ``fetch()`` as a console error ("Failed to load
resource"); the tests list the ones they provoke on purpose (the refused map's ``POST /plan``,
the 409 of ``POST /robot/pose``) and fail on any other console error or page error.
"""

from __future__ import annotations

import math
import re
import time

import pytest

from tests.support.procs import wait_for
from tests.support.stack import START, TERMINAL, scenario, wait_terminal

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]

CENTRE_MAP = '{"name": "typo", "obstacles": [{"id": "1", "kind": "circle", "centre": [1500, 2000], "radius": 450}]}'
OBSTACLE_MAP = '{"name": "typo", "obstacle": [{"id": "1", "kind": "circle", "center": [1500, 2000], "radius": 450}]}'
GOOD_MAP = '{"name": "pasted-one", "obstacles": [{"id": "p", "kind": "circle", "center": [1500, 1500], "radius": 300}]}'
OPEN_MAP = {"name": "open", "obstacles": []}
FAR_GOAL = {"x": 3500, "y": 3300}
LOAD_ERROR = re.compile(r"^Failed to load resource: the server responded with a status of (\d{3})")


@pytest.fixture
def idle(stack):
    """No active mission, the simulated robot at the paper's start pose, before and after."""
    def settle():
        active = stack.client.get("/robot").json()["active_mission"]
        if active:
            stack.client.post(f"/missions/{active}/cancel")
            wait_terminal(stack.client, active, 10)

        def still():  # the wheels ramp down after a cancel: teleport a robot at rest
            odom = stack.client.get("/robot").json()["odometry"]
            return odom and abs(odom["vl"]) < 1e-6 and abs(odom["vr"]) < 1e-6
        assert wait_for(still, 5.0, 0.02), stack.client.get("/robot").json()
        stack.set_sim_pose(START)
    settle()
    yield stack
    settle()


class Page:
    """A dashboard tab and what went wrong in it."""

    def __init__(self, browser, stack, width: int, height: int, route=None):  # noqa: F811
        self.page = browser.new_page(viewport={"width": width, "height": height})
        self.problems: list[str] = []
        self.page.on("console", self._console)
        self.page.on("pageerror", lambda e: self.problems.append(f"page error: {e}"))
        if route is not None:
            route(self.page)
        self.page.goto(stack.url + "/", wait_until="load")
        self.page.wait_for_selector("body[data-ready='true']", timeout=10_000)
        self.page.wait_for_selector("#chip-link[data-ok='yes']", timeout=10_000)

    def _console(self, m) -> None:
        if m.type == "error":
            self.problems.append(f"console.error: {m.text} @ {m.location.get('url', '')}")

    def unexpected(self, allowed: set[tuple[str, int]] = frozenset()) -> list[str]:
        """The problems but the HTTP errors in ``allowed`` ((path, status) pairs)."""
        out = []
        for p in self.problems:
            m = LOAD_ERROR.search(p.removeprefix("console.error: "))
            if m and any(p.split(" @ ")[-1].endswith(path) and int(m.group(1)) == code for path, code in allowed):
                continue
            out.append(p)
        return out

    def __getattr__(self, name):
        return getattr(self.page, name)


def _box(page, selector: str) -> dict:
    return page.eval_on_selector(selector, "e => { const r = e.getBoundingClientRect();"
                                           " return {left: r.left, top: r.top, right: r.right, bottom: r.bottom}; }")


def _on_screen(page, selector: str) -> None:
    b, vp = _box(page, selector), page.viewport_size
    assert b["bottom"] > b["top"], f"{selector} is not displayed: {b}"
    assert 0 <= b["left"] and b["right"] <= vp["width"] and 0 <= b["top"] and b["bottom"] <= vp["height"], \
        f"{selector} at {b} is not inside the {vp['width']}x{vp['height']} viewport"


def _near(page, message: str, control: str, max_gap_px: float = 90.0) -> None:
    """``message`` is displayed on screen within ``max_gap_px`` below (or beside) ``control``."""
    _on_screen(page, message)
    m, c = _box(page, message), _box(page, control)
    gap = max(m["top"] - c["bottom"], c["top"] - m["bottom"], 0.0)
    assert gap <= max_gap_px, f"{message} ({m}) is {gap:.0f} px away from {control} ({c})"


def _state(page) -> dict:
    return page.evaluate("window.dashboard.state()")


def _wait_state(page, states: tuple[str, ...], timeout_s: float) -> str:
    page.wait_for_function("states => states.includes(document.querySelector('#mission-state').dataset.state)",
                           arg=list(states), timeout=timeout_s * 1000)
    return page.eval_on_selector("#mission-state", "e => e.dataset.state")


def _pixel(page, x_mm: float, y_mm: float, radius_px: int = 0) -> list[list[int]]:
    """The map canvas's RGB pixels around the world point (x, y) mm (a square of 2r+1 px)."""
    return page.evaluate(
        """([x, y, r]) => {
          const v = window.dashboard.view, c = v.canvas, [sx, sy] = v.toScreen(x, y);
          const px = Math.round(sx * v.dpr), py = Math.round(sy * v.dpr);
          const d = c.getContext('2d').getImageData(px - r, py - r, 2 * r + 1, 2 * r + 1).data, out = [];
          for (let i = 0; i < d.length; i += 4) out.push([d[i], d[i + 1], d[i + 2]]);
          return out; }""", [x_mm, y_mm, radius_px])


def _rgb(hex_colour: str) -> tuple[int, int, int]:
    h = hex_colour.lstrip("#")
    return int(h[0:2], 16), int(h[2:4], 16), int(h[4:6], 16)


def _dist(a, b) -> float:
    return math.dist(tuple(a[:3]), tuple(b[:3]))


def _css_rgb(text: str) -> tuple[int, int, int]:
    return tuple(int(v) for v in re.findall(r"\d+", text)[:3])


def _redrawn(page) -> None:
    n = _state(page)["drawn"]
    page.evaluate("window.dashboard.view.redraw()")
    page.wait_for_function(f"() => window.dashboard.state().drawn > {n}", timeout=5_000)


def test_a_bad_pasted_map_is_refused_with_the_services_message_and_the_page_keeps_working(browser, idle):  # noqa: F811
    page = Page(browser, idle, 1280, 720)
    try:
        page.select_option("#scenario", "table-1")
        page.click("#load-scenario")
        page.wait_for_selector("#map-count[data-count='3']")
        fill = _rgb(page.evaluate("MapView.COLORS.obstacleFill"))
        inside = (1500 + 250, 2000)  # in obstacle 1 (r 450), away from its label
        assert _dist(_pixel(page, *inside)[0], fill) < 8

        # "centre" for "center": the service's message, next to the paste control; the old map stays
        page.click("#paste summary")
        page.fill("#map-json", CENTRE_MAP)
        page.click("#load-json")
        page.wait_for_selector("#map-msg[data-kind='error']", timeout=5_000)
        text = page.inner_text("#map-msg")
        assert "'centre'" in text and "('1')" in text and "did you mean 'center'" in text, text
        assert page.eval_on_selector("#map-msg", "e => e.dataset.source") == "service"
        assert "still showing table-1" in text
        _near(page, "#map-msg", "#load-json")
        assert page.inner_text("#map-name") == "table-1" and _state(page)["obstacles"] == 3
        _redrawn(page)
        assert _dist(_pixel(page, *inside)[0], fill) < 8, "the previous map is no longer drawn"

        # an unknown top-level field: refused, naming the field and the nearest valid one
        page.fill("#map-json", OBSTACLE_MAP)
        page.click("#load-json")
        page.wait_for_function("() => document.querySelector('#map-msg').textContent.includes(\"'obstacle'\")",
                               timeout=5_000)
        text = page.inner_text("#map-msg")
        assert "unknown field 'obstacle'" in text and "did you mean 'obstacles'" in text, text
        assert _state(page)["obstacles"] == 3
        page.fill("#map-json", '{"obstacles": [}')
        page.click("#load-json")
        page.wait_for_function("() => document.querySelector('#map-msg').textContent.includes('not valid JSON')",
                               timeout=5_000)

        # the page still works: a good map loads and plans; a missing goal is said next to Preview
        page.fill("#map-json", GOOD_MAP)
        page.click("#load-json")
        page.wait_for_selector("#map-count[data-count='1']", timeout=5_000)
        assert page.inner_text("#map-name") == "pasted-one"
        assert page.eval_on_selector("#map-msg", "e => e.dataset.kind") == "info"
        page.click("#preview")
        page.wait_for_selector("#plan-msg[data-kind='error']", timeout=5_000)
        assert "goal" in page.inner_text("#plan-msg")
        _near(page, "#plan-msg", "#preview")
        page.evaluate("window.dashboard.setGoal(3000, 3000)")
        page.click("#preview")
        page.wait_for_selector("#plan-info[data-status='ok']", timeout=10_000)
        _redrawn(page)
        assert _dist(_pixel(page, 1500 + 150, 1500)[0], fill) < 8  # the pasted obstacle is drawn
        assert page.unexpected({("/plan", 422)}) == []
    finally:
        page.close()


@pytest.mark.serial  # a real-time mission watched from two Chromium tabs: beside other workers it ended robot_lost
def test_a_mission_started_over_http_is_drawn_with_its_map_and_the_view_fits_it(browser, idle):  # noqa: F811
    page = Page(browser, idle, 1280, 720)
    pages = [page]
    sc = scenario("table-4")
    try:
        assert page.inner_text("#map-name") == "none loaded"
        r = idle.client.post("/missions", json={"map": sc["map"], "goal": {"x": 7500, "y": 7500},
                                                "speed_mm_s": 100})
        assert r.status_code == 201, r.text
        mid = r.json()["id"]
        n = len(sc["map"]["obstacles"])

        def drawn_and_fitted(p) -> None:
            p.wait_for_selector(f"#map-count[data-count='{n}']", timeout=10_000)
            assert p.inner_text("#map-count") == f"{n} obstacles"
            assert p.inner_text("#map-name") == sc["map"]["name"]
            p.wait_for_function(f"() => document.querySelector('#mission-id').textContent.trim() === '{mid}'",
                                timeout=10_000)
            canvas = _box(p, "#map")
            for ob in sc["map"]["obstacles"]:
                (cx, cy), rad = ob["center"], ob["radius"]
                a = p.evaluate("([x, y]) => window.dashboard.worldToScreen(x, y)", [cx - rad, cy + rad])
                b = p.evaluate("([x, y]) => window.dashboard.worldToScreen(x, y)", [cx + rad, cy - rad])
                assert canvas["left"] <= a["x"] and b["x"] <= canvas["right"], (ob, a, b, canvas)
                assert canvas["top"] <= a["y"] and b["y"] <= canvas["bottom"], (ob, a, b, canvas)
            # the view is the fitted one (fitting again changes next to nothing), not a corner of it
            before = _state(p)["view"]["scale"]
            p.evaluate("window.dashboard.fit()")
            assert abs(_state(p)["view"]["scale"] / before - 1) < 0.05
            fill = _rgb(p.evaluate("MapView.COLORS.obstacleFill"))
            _redrawn(p)
            far = sc["map"]["obstacles"][2]  # (6400, 6000): out of the default view
            assert _dist(_pixel(p, far["center"][0] + far["radius"] / 2, far["center"][1])[0], fill) < 8

        drawn_and_fitted(page)
        # a tab opened while the mission runs gets it from the hello message
        late = Page(browser, idle, 1400, 900)
        pages.append(late)
        drawn_and_fitted(late)
        assert idle.client.get(f"/missions/{mid}").json()["state"] in ("planning", "running")
        idle.client.post(f"/missions/{mid}/cancel")
        assert wait_terminal(idle.client, mid, 10)["state"] == "canceled"
        for p in pages:
            assert p.unexpected() == []
    finally:
        for p in pages:
            p.close()


def test_robot_to_start_teleports_the_sim_robot_and_shows_the_409_next_to_the_button(browser, idle):  # noqa: F811
    idle.set_sim_pose((1500.0, 700.0, -1.0))
    page = Page(browser, idle, 1280, 720)
    try:
        assert "start (200, 0) mm" in page.inner_text("#start-pose")
        page.click("#reset-pose")
        page.wait_for_selector("#robot-msg[data-kind='info']", timeout=5_000)
        deadline = time.monotonic() + 5
        while True:
            odom = idle.client.get("/robot").json()["odometry"]
            if math.hypot(odom["x"] - START[0], odom["y"] - START[1]) < 2 and abs(odom["theta"] - START[2]) < 0.01:
                break
            assert time.monotonic() < deadline, odom
            time.sleep(0.05)
        page.wait_for_function(
            f"() => {{ const e = document.querySelector('#pose');"
            f" return Math.hypot(e.dataset.x - {START[0]}, e.dataset.y - {START[1]}) < 2; }}", timeout=5_000)
        assert _state(page)["trail"] <= 2  # the teleport is not drawn as a drive across the map

        # while a mission runs the service refuses (409); the page says why, next to the button
        r = idle.client.post("/missions", json={"map": OPEN_MAP, "goal": FAR_GOAL, "speed_mm_s": 150})
        assert r.status_code == 201, r.text
        mid = r.json()["id"]
        assert _wait_state(page, ("running",), 10) == "running"
        page.click("#reset-pose")
        page.wait_for_selector("#robot-msg[data-kind='error']", timeout=5_000)
        text = page.inner_text("#robot-msg")
        assert "Robot to start" in text and mid in text and "active" in text, text
        _near(page, "#robot-msg", "#reset-pose")
        time.sleep(0.5)
        odom = idle.client.get("/robot").json()["odometry"]
        assert math.hypot(odom["x"] - START[0], odom["y"] - START[1]) > 30, "the robot was moved mid-mission"
        assert idle.client.get(f"/missions/{mid}").json()["state"] == "running"
        assert page.unexpected({("/robot/pose", 409)}) == []
    finally:
        page.close()


SIZES = ((1280, 720), (1400, 900), (1920, 1080))


def _buttons_inside(page, label: str) -> None:
    """Pause, Resume and Cancel fully inside their card's padding, the side column and the viewport."""
    for sel in ("#pause", "#resume", "#cancel"):
        b = _box(page, sel)
        card = page.eval_on_selector(sel, """e => { const c = e.closest('.card'), r = c.getBoundingClientRect(),
            s = getComputedStyle(c); return {left: r.left + parseFloat(s.paddingLeft),
            right: r.right - parseFloat(s.paddingRight)}; }""")
        assert card["left"] - 0.5 <= b["left"] and b["right"] <= card["right"] + 0.5, (label, sel, b, card)
        _on_screen(page, sel)
        cx, cy = (b["left"] + b["right"]) / 2, (b["top"] + b["bottom"]) / 2
        hit = page.evaluate("([x, y]) => document.elementFromPoint(x, y).id", [cx, cy])
        assert hit == sel[1:], f"{label}: the middle of {sel} ({b}) shows #{hit}"  # not covered, not clipped
    side = page.eval_on_selector(".side", "e => [e.scrollWidth, e.clientWidth]")
    assert side[0] <= side[1], f"{label}: the side column overflows sideways: {side}"


def test_mission_buttons_fit_at_every_size_and_the_trail_has_its_own_colour(browser, idle, tmp_path):  # noqa: F811
    page = Page(browser, idle, *SIZES[0])
    try:
        page.select_option("#scenario", "table-1")
        page.click("#load-scenario")
        page.evaluate("window.dashboard.setGoal(900, 700)")  # ahead of the robot (it faces 45 degrees)
        page.fill("#speed-in", "300")
        page.click("#dispatch")
        assert _wait_state(page, ("running",), 10) == "running"
        # the page's own mission keeps the page's map (the feed may report it before POST answers)
        time.sleep(0.5)
        assert page.inner_text("#map-name") == "table-1"
        _buttons_inside(page, "running at 1280x720")
        assert _wait_state(page, TERMINAL, 20) == "succeeded"
        for w, h in SIZES:
            page.set_viewport_size({"width": w, "height": h})
            page.wait_for_function(f"() => window.innerWidth === {w}")
            _redrawn(page)
            _buttons_inside(page, f"succeeded at {w}x{h}")
            page.screenshot(path=str(tmp_path / f"dashboard-{w}x{h}.png"))

        # the trail: its own colour, far from the safe free segments' green and every other line,
        # in the legend in that very colour, and on the canvas where the robot drove
        colours = page.evaluate("MapView.COLORS")
        trail = _rgb(colours["trail"])
        for other in ("segSafe", "segBad", "path", "preview", "goal", "danger"):
            assert _dist(trail, _rgb(colours[other])) >= 100, (other, colours[other], colours["trail"])
        legend = page.eval_on_selector("#legend .sw.trail", "e => getComputedStyle(e).borderTopColor")
        assert _css_rgb(legend) == trail
        assert "trail" in page.inner_text("#legend")
        page.set_viewport_size({"width": 1280, "height": 720})
        page.wait_for_function("() => { const v = window.dashboard.view;"
                               " return innerWidth === 1280 && v.w === v.canvas.clientWidth; }")
        page.evaluate("window.dashboard.fit()")
        _redrawn(page)
        pts = page.evaluate("""() => { const v = window.dashboard.view;  // the trail points in the clear
            return v.trail.filter(([x, y]) => { const [sx, sy] = v.toScreen(x, y);   // area: not under the
              return sx > 60 && sx < v.w - 70 && sy > 80 && sy < v.h - 100; }); }""")  # axes nor the legend
        robot = _state(page)["pose"]
        sample = [p for p in pts
                  if math.hypot(p[0] - robot["x"], p[1] - robot["y"]) > 150 and math.hypot(p[0] - START[0], p[1] - START[1]) > 80]
        assert len(sample) >= 5, pts
        green = _rgb(colours["segSafe"])
        for p in sample[:: max(len(sample) // 8, 1)]:
            best = min(_pixel(page, p[0], p[1], 2), key=lambda c: _dist(c, trail))
            assert _dist(best, trail) < 60 and _dist(best, green) > 100, (p, best)

        # a second mission canceled from the page: the buttons stay inside in that state too
        page.evaluate("window.dashboard.setGoal(2200, 700)")
        page.click("#dispatch")
        assert _wait_state(page, ("running",), 10) == "running"
        page.click("#cancel")
        assert _wait_state(page, TERMINAL, 10) == "canceled"
        for w, h in SIZES[:2]:
            page.set_viewport_size({"width": w, "height": h})
            page.wait_for_function(f"() => window.innerWidth === {w}")
            _buttons_inside(page, f"canceled at {w}x{h}")
        assert page.unexpected() == []
    finally:
        page.close()


def test_alarms_and_an_unknown_pose_from_get_robot_are_shown_and_the_pose_can_be_set(browser, idle):  # noqa: F811
    """GET /robot is fed to the page (the fields other branches add); POST /robot/pose is real."""
    fields = {"alarms", "pose_known", "odometry_rejected", "odometry_accepted"}
    feed = {"extra": {
        "alarms": [
            {"code": "foreign_command", "message": "another controller drives khepera/cmd/wheels", "count": 3,
             "first_at": time.time() - 5, "last_at": time.time(), "active": True},
            {"code": "command_refused", "message": "the robot refused our commands", "count": 1,
             "first_at": time.time() - 60, "last_at": time.time() - 58, "active": False},
        ],
        "pose_known": False,
        "odometry_rejected": {"out_of_order": 2, "future": 1, "impossible": 0, "malformed": 0},
        "odometry_accepted": 1200,
    }}

    def route(page) -> None:
        def answer(r) -> None:
            if r.request.method != "GET":
                r.continue_()
                return
            real = r.fetch().json()
            r.fulfill(json={**{k: v for k, v in real.items() if k not in fields}, **feed["extra"]})
        page.route(re.compile(r"/robot$"), answer)

    page = Page(browser, idle, 1280, 720, route=route)
    try:
        page.wait_for_selector("#alarm-banner:not([hidden])", timeout=5_000)
        assert page.eval_on_selector("#alarm-banner", "e => e.dataset.codes") == "foreign_command"
        text = page.inner_text("#alarm-banner")
        assert "another controller drives khepera/cmd/wheels" in text and "×3" in text and "refused" not in text
        _on_screen(page, "#alarm-banner")
        page.wait_for_selector("#pose-banner:not([hidden])", timeout=5_000)
        assert "Pose unknown — set the pose" in page.inner_text("#pose-banner")
        _on_screen(page, "#pose-set")
        assert page.input_value("#pose-x") == "200" and page.input_value("#pose-y") == "0"
        rejected = page.inner_text("#odom-rejected")
        assert "2 out of order" in rejected and "1 future" in rejected and "impossible" not in rejected

        # the banner's control sets the pose on the real service (sim: teleports the robot)
        page.fill("#pose-x", "900")
        page.fill("#pose-y", "300")
        page.fill("#pose-theta", "0.5")
        page.click("#pose-set")
        page.wait_for_selector("#pose-msg[data-kind='info']", timeout=5_000)
        _near(page, "#pose-msg", "#pose-set")
        odom = idle.client.get("/robot").json()["odometry"]
        assert math.hypot(odom["x"] - 900, odom["y"] - 300) < 2 and abs(odom["theta"] - 0.5) < 0.01, odom

        # the alarm over, the pose known: nothing shown; the fields absent: nothing shown either
        feed["extra"] = {"alarms": [{**feed["extra"]["alarms"][0], "active": False}], "pose_known": True,
                         "odometry_rejected": {"out_of_order": 0}}
        page.wait_for_selector("#alarm-banner[hidden]", state="attached", timeout=5_000)
        page.wait_for_selector("#pose-banner[hidden]", state="attached", timeout=5_000)
        page.wait_for_selector("#odom-rejected[hidden]", state="attached", timeout=5_000)
        feed["extra"] = {"alarms": feed["extra"]["alarms"][:0] + [{"code": "x", "active": True}], "pose_known": False}
        page.wait_for_selector("#alarm-banner:not([hidden])", timeout=5_000)
        feed["extra"] = {}
        page.wait_for_selector("#alarm-banner[hidden]", state="attached", timeout=5_000)
        page.wait_for_selector("#pose-banner[hidden]", state="attached", timeout=5_000)
        assert page.unexpected() == []
    finally:
        page.close()
