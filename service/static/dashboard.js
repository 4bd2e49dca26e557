/* The Khepera IV live dashboard: REST controls (maps, plan preview, missions, emergency stop)
   and the live feed of /ws/live (pose, connection state, mission, path, telemetry).
   Vanilla JavaScript, no build step, no network beyond this service. */
"use strict";

(function () {
  const $ = (id) => document.getElementById(id);
  const TOKEN_KEY = "khepera-nav.api-token";
  const ACTIVE = ["queued", "planning", "running", "paused"];
  const TRAIL_MAX = 50000;

  const view = new MapView($("map"));
  const chart = new ErrorChart($("chart"));
  const st = {
    config: null, scenarios: [], start: null,
    map: null, mapName: null,
    goal: null, preview: null,
    mission: null, missionPath: null,
    pose: null, frames: 0, lastFrameAt: 0,
    ws: null, wsOpen: false, retry: 500,
    token: sessionStorage.getItem(TOKEN_KEY) || "",
  };

  // -- small helpers ----------------------------------------------------------------------------
  const fmt = (v, d = 0) => {
    if (v === null || v === undefined || !Number.isFinite(Number(v))) return "–";
    const n = Number(v);
    return (Math.abs(n) < 0.5 * Math.pow(10, -d) ? 0 : n).toFixed(d); // no "-0.0"
  };
  const plural = (n, one, many) => `${n} ${n === 1 ? one : many}`;
  const mm = (v, d = 0) => (fmt(v, d) === "–" ? "–" : `${fmt(v, d)} mm`);

  function say(text, kind = "info") {
    const m = $("message");
    m.textContent = text || "";
    m.dataset.kind = text ? kind : "";
    clearTimeout(say._t);
    if (text && kind === "info") say._t = setTimeout(() => { if (m.textContent === text) say(""); }, 6000);
  }

  function chip(id, ok, text, title) {
    const c = $(id);
    c.dataset.ok = ok;
    c.querySelector("b").textContent = text;
    if (title) c.title = title;
  }

  class ApiError extends Error {
    constructor(status, code, message) { super(message); this.status = status; this.code = code; }
  }

  async function api(method, path, body) {
    const headers = { accept: "application/json" };
    if (body !== undefined) headers["content-type"] = "application/json";
    if (st.token) headers.authorization = `Bearer ${st.token}`;
    const r = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
    let doc = null;
    try { doc = await r.json(); } catch (_) { doc = null; }
    if (!r.ok) {
      const d = doc && doc.detail;
      let code = "http_" + r.status, msg = `${method} ${path}: HTTP ${r.status}`;
      if (d && typeof d === "object" && !Array.isArray(d)) { code = d.code || code; msg = d.message || msg; }
      else if (Array.isArray(d) && d.length) { code = "invalid_request"; msg = d.map((e) => `${(e.loc || []).join(".")}: ${e.msg}`).join("; "); }
      if (r.status === 401) showToken(true, "The service refused the request: enter its API token.", true);
      throw new ApiError(r.status, code, msg);
    }
    return doc;
  }

  async function guarded(what, fn) {
    try { return await fn(); } catch (e) {
      say(`${what}: ${e.message}`, "error");
      return undefined;
    }
  }

  // -- API token ---------------------------------------------------------------------------------
  /* ask: show the token field (a refused request asks again even when a token is set) */
  function showToken(show, note, ask) {
    const asking = ask || !st.token;
    $("card-token").hidden = !(show && asking);
    $("token-set").hidden = !(show && !asking);
    $("token-state").textContent = note || "";
    if (show && asking) $("token").focus();
  }

  $("token-form").addEventListener("submit", (e) => {
    e.preventDefault();
    st.token = $("token").value.trim();
    if (st.token) sessionStorage.setItem(TOKEN_KEY, st.token); else sessionStorage.removeItem(TOKEN_KEY);
    $("token").value = "";
    showToken(true, st.token ? "" : "No token: requests that move the robot will be refused.");
    if (st.token) say("API token saved for this tab.");
  });
  $("token-set").addEventListener("click", () => showToken(true, "", true));

  // -- maps --------------------------------------------------------------------------------------
  function setMap(doc, name, goals) {
    st.map = doc; st.mapName = name;
    st.preview = null; view.preview = null;
    if (!st.mission || !ACTIVE.includes(st.mission.state)) { view.path = null; }
    view.map = doc;
    view.paperGoals = goals || [];
    view.start = st.start;
    $("map-name").textContent = name;
    $("map-name").dataset.name = name;
    $("plan-info").textContent = ""; $("plan-info").dataset.status = "";
    $("map-hint").textContent = "click: set the goal · drag: pan · wheel: zoom";
    view.fit();
  }

  function loadScenario(name) {
    const sc = st.scenarios.find((s) => s.name === name);
    if (!sc) { say(`no scenario ${name}`, "error"); return false; }
    setMap(sc.map, sc.name, sc.goals);
    say(`Loaded ${sc.name}: ${sc.map.obstacles.length} obstacles.`);
    return true;
  }

  $("scenario").addEventListener("change", () => {
    const sc = st.scenarios.find((s) => s.name === $("scenario").value);
    $("scenario-about").textContent = sc ? sc.paper_reports : "";
    $("scenario-about").title = sc ? sc.paper_reports : "";
  });
  $("load-scenario").addEventListener("click", () => loadScenario($("scenario").value));
  $("load-json").addEventListener("click", () => {
    let doc;
    try { doc = JSON.parse($("map-json").value); } catch (e) { say(`Map JSON: ${e.message}`, "error"); return; }
    if (!doc || typeof doc !== "object" || !Array.isArray(doc.obstacles)) {
      say("Map JSON: expected a Map document, an object with an \"obstacles\" list", "error"); return;
    }
    setMap(doc, doc.name || "pasted map", []);
    say(`Loaded ${doc.name || "the pasted map"} (${doc.obstacles.length} obstacles); the service validates it when you preview or dispatch.`);
  });

  // -- goal --------------------------------------------------------------------------------------
  function setGoal(x, y, note) {
    st.goal = [x, y];
    view.goal = st.goal;
    $("map-hint").hidden = true;
    $("goal-x").value = String(Math.round(x * 10) / 10);
    $("goal-y").value = String(Math.round(y * 10) / 10);
    if (st.preview) { st.preview = null; view.preview = null; $("plan-info").textContent = ""; $("plan-info").dataset.status = ""; }
    view.redraw();
    if (note) say(note);
  }
  view.onClick = (p) => setGoal(p.x, p.y, `Goal set to (${Math.round(p.x)}, ${Math.round(p.y)}) mm${p.snapped ? " (the scenario's goal)" : ""}.`);
  for (const id of ["goal-x", "goal-y"]) {
    $(id).addEventListener("change", () => {
      const x = parseFloat($("goal-x").value), y = parseFloat($("goal-y").value);
      if (Number.isFinite(x) && Number.isFinite(y)) setGoal(x, y);
    });
  }

  function requestBase() {
    if (!st.map) { say("Load a map first (a paper scenario or pasted JSON).", "error"); return null; }
    if (!st.goal) { say("Click on the map to set the goal.", "error"); return null; }
    return { map: st.map, goal: { x: st.goal[0], y: st.goal[1] }, planner: $("planner").value };
  }

  // -- plan preview ------------------------------------------------------------------------------
  function describePlan(doc) {
    const parts = [`<b>${doc.planner}</b>`, doc.status];
    if (doc.length_mm !== null && doc.length_mm !== undefined) parts.push(`${fmt(doc.length_mm)} mm long`);
    if (doc.min_clearance_mm !== null && doc.min_clearance_mm !== undefined) parts.push(`clearance ${fmt(doc.min_clearance_mm, 1)} mm`);
    parts.push(plural((doc.turning_points || []).length, "turning point", "turning points"));
    if ((doc.free_segments || []).length) {
      const bad = doc.free_segments.filter((s) => !s.safe).length;
      parts.push(`${plural(doc.free_segments.length, "free segment", "free segments")} (${bad} dangerous)`);
    }
    if (doc.plan_time_ms !== undefined) parts.push(`${fmt(doc.plan_time_ms, 1)} ms`);
    let html = parts.join(" · ");
    if (doc.reason) html += `<br>${escapeHtml(String(doc.reason))}`;
    return html;
  }

  function escapeHtml(s) { return s.replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" })[c]); }

  $("preview").addEventListener("click", () => guarded("Preview", async () => {
    const req = requestBase();
    if (!req) return;
    const doc = await api("POST", "/plan", req);
    st.preview = doc; view.preview = doc; view.redraw();
    $("plan-info").innerHTML = describePlan(doc);
    $("plan-info").dataset.status = doc.status;
  }));

  // -- missions ----------------------------------------------------------------------------------
  $("dispatch").addEventListener("click", () => guarded("Dispatch", async () => {
    const req = requestBase();
    if (!req) return;
    const speed = parseFloat($("speed-in").value);
    if (Number.isFinite(speed) && speed > 0) req.speed_mm_s = speed;
    const doc = await api("POST", "/missions", req);
    view.trail = [];
    showMission(doc);
    say(`Mission ${doc.id} dispatched.`);
  }));

  function missionAction(action) {
    return () => guarded(action[0].toUpperCase() + action.slice(1), async () => {
      if (!st.mission) return;
      const doc = await api("POST", `/missions/${st.mission.id}/${action}`);
      showMission(doc);
    });
  }
  $("pause").addEventListener("click", missionAction("pause"));
  $("resume").addEventListener("click", missionAction("resume"));
  $("cancel").addEventListener("click", missionAction("cancel"));

  $("estop").addEventListener("click", () => guarded("Emergency stop", async () => {
    const r = await api("POST", "/robot/stop");
    if (r && r.mission) showMission(r.mission);
    say("Emergency stop: wheels set to zero.", "info");
  }));

  /* the path the mission drives replaces the preview, on the map and in the plan line */
  function showMissionPath(doc) {
    st.missionPath = doc; view.path = doc;
    st.preview = null; view.preview = null;
    $("plan-info").innerHTML = `Mission path: ${describePlan(doc)}`;
    $("plan-info").dataset.status = doc.status;
    view.redraw();
  }

  async function fetchMissionPath(id) {
    try {
      const doc = await api("GET", `/missions/${id}/path`);
      if (st.mission && st.mission.id === id) showMissionPath(doc);
    } catch (_) { /* not planned yet */ }
  }

  function showMission(doc) {
    if (!doc) return;
    const prev = st.mission;
    const isNew = !prev || prev.id !== doc.id;
    st.mission = doc;
    if (isNew) {
      chart.reset();
      st.missionPath = null;
      if (prev) view.path = null;
      ["xe", "ye", "thetae"].forEach((k) => { $(k).textContent = "–"; });
      view.reference = null;
    }
    if (doc.goal) { st.goal = st.goal || [doc.goal.x, doc.goal.y]; view.goal = [doc.goal.x, doc.goal.y]; }
    view.tolerance = doc.tolerance_mm || view.tolerance;
    const state = doc.state;
    $("mission-id").textContent = doc.id;
    $("mission-state").textContent = state;
    $("mission-state").dataset.state = state;
    const p = doc.progress || {};
    $("mission-phase").textContent = state === "running" && p.phase ? `phase: ${p.phase}` : "";
    const total = p.path_length_mm || (doc.path && doc.path.length_mm) || null;
    let frac = 0;
    if (state === "succeeded") frac = 1;
    else if (total && p.distance_done_mm !== undefined && p.distance_done_mm !== null) frac = Math.min(Math.max(p.distance_done_mm / total, 0), 1);
    $("progress-bar").style.width = `${(frac * 100).toFixed(1)}%`;
    $("progress-text").textContent = `${Math.round(frac * 100)} %`;
    $("remaining").textContent = mm(p.distance_remaining_mm);
    $("elapsed").textContent = p.elapsed_s === undefined || p.elapsed_s === null ? "–" : `${fmt(p.elapsed_s, 1)} s`;
    $("path-length").textContent = mm(total);
    const res = $("mission-result");
    if (doc.error) {
      res.dataset.errorCode = doc.error.code || "";
      res.textContent = `${doc.error.code}: ${doc.error.message || ""}`;
    } else if (doc.result) {
      res.dataset.errorCode = "";
      const r = doc.result;
      res.textContent = `${r.reached ? "Reached" : "Not reached"} in ${fmt(r.time_s, 1)} s · final error ${fmt(r.final_error_mm, 1)} mm · ` +
        `max |yₑ| ${fmt(r.max_lateral_error_mm, 1)} mm · driven clearance ${fmt(r.min_clearance_mm, 0)} mm`;
    } else { res.dataset.errorCode = ""; res.textContent = ""; }
    if (!ACTIVE.includes(state)) view.reference = null;
    $("pause").disabled = state !== "running";
    $("resume").disabled = state !== "paused";
    $("cancel").disabled = !ACTIVE.includes(state);
    if ((state === "running" || state === "paused") && !st.missionPath && !fetchMissionPath._busy) {
      fetchMissionPath._busy = true;
      fetchMissionPath(doc.id).finally(() => { fetchMissionPath._busy = false; });
    }
    document.body.dataset.missionState = state;
    view.redraw();
  }

  // -- live feed ---------------------------------------------------------------------------------
  function showPose(p) {
    st.pose = p;
    const el = $("pose");
    if (!p) { el.textContent = "no odometry"; el.dataset.x = el.dataset.y = el.dataset.theta = ""; view.robot = null; return; }
    el.dataset.x = p.x.toFixed(2); el.dataset.y = p.y.toFixed(2); el.dataset.theta = p.theta.toFixed(5);
    el.textContent = `x ${p.x.toFixed(1)} mm · y ${p.y.toFixed(1)} mm · θ ${(p.theta * 180 / Math.PI).toFixed(1)}°`;
    $("speed").textContent = `v ${fmt(p.v, 0)} mm/s · ω ${fmt(p.w, 2)} rad/s · wheels ${fmt(p.vl, 0)} / ${fmt(p.vr, 0)} mm/s`;
    view.robot = { x: p.x, y: p.y, theta: p.theta };
    const t = view.trail, last = t[t.length - 1];
    if (!last || Math.hypot(last[0] - p.x, last[1] - p.y) > 3) {
      t.push([p.x, p.y]);
      if (t.length > TRAIL_MAX) t.splice(0, t.length - TRAIL_MAX);
    }
    view.redraw();
  }

  function showTelemetry(d) {
    if (st.mission && d.mission_id && d.mission_id !== st.mission.id) return;
    $("xe").textContent = mm(d.xe, 1);
    $("ye").textContent = mm(d.ye, 1);
    $("thetae").textContent = d.thetae === null || d.thetae === undefined ? "–" : `${fmt(d.thetae, 3)} rad`;
    chart.push(d.t, d.xe, d.ye, d.thetae);
    view.reference = d.phase === "tracking" ? { x: d.xr, y: d.yr } : null;
  }

  function showLinks(f) {
    const r = f.robot || {};
    if (r.connected) chip("chip-robot", "yes", "connected", `odometry ${fmt(r.odom_age_ms, 0)} ms old · HAL ${r.hal}`);
    else if (r.alive) chip("chip-robot", "warn", "no odometry", "liveliness token present, odometry stale");
    else chip("chip-robot", "no", "offline", r.hal_error || "no fresh odometry");
    const c = f.controller || {};
    if (c.control_loop && c.alive !== false) chip("chip-controller", "yes", c.active_mission ? "driving" : "ready", "control loop running");
    else chip("chip-controller", "no", c.control_loop ? "no token" : "loop stopped");
  }

  function onMessage(ev) {
    let m;
    try { m = JSON.parse(ev.data); } catch (_) { return; }
    if (m.type === "hello") {
      if (m.mission) showMission(m.mission);
      if (m.path && m.mission && ACTIVE.includes(m.mission.state)) showMissionPath(m.path);
      return;
    }
    if (m.type !== "frame") return;
    st.frames += 1; st.lastFrameAt = performance.now();
    document.body.dataset.frames = String(st.frames);
    showPose(m.pose);
    showLinks(m);
    if (m.path) showMissionPath(m.path);
    if (m.mission) showMission(m.mission);
    if (m.telemetry) showTelemetry(m.telemetry);
  }

  function connect() {
    const url = `${location.protocol === "https:" ? "wss" : "ws"}://${location.host}${(st.config && st.config.live_path) || "/ws/live"}`;
    const ws = new WebSocket(url);
    st.ws = ws;
    ws.onopen = () => { st.wsOpen = true; st.retry = 500; chip("chip-link", "yes", "live", url); };
    ws.onmessage = onMessage;
    ws.onclose = () => {
      st.wsOpen = false;
      chip("chip-link", "no", "reconnecting");
      chip("chip-controller", "no", "unreachable");
      chip("chip-robot", "unknown", "unknown");
      setTimeout(connect, st.retry);
      st.retry = Math.min(st.retry * 2, 5000);
    };
  }

  // a link that stays open but delivers nothing is not live
  setInterval(() => {
    if (st.wsOpen && performance.now() - st.lastFrameAt > 1500) chip("chip-link", "warn", "stalled");
  }, 500);

  // -- view buttons ------------------------------------------------------------------------------
  $("zoom-in").addEventListener("click", () => view.zoomAt(1.4, view.w / 2, view.h / 2));
  $("zoom-out").addEventListener("click", () => view.zoomAt(1 / 1.4, view.w / 2, view.h / 2));
  $("zoom-fit").addEventListener("click", () => view.fit());
  $("follow").addEventListener("click", () => {
    view.follow = !view.follow;
    $("follow").setAttribute("aria-pressed", String(view.follow));
    view.redraw();
  });

  // -- start -------------------------------------------------------------------------------------
  async function init() {
    const [config, sc] = await Promise.all([api("GET", "/ui/config"), api("GET", "/scenarios")]);
    st.config = config;
    st.scenarios = sc.scenarios;
    st.start = sc.start;
    view.robotRadius = config.robot_radius_mm;
    view.tolerance = config.default_tolerance_mm;
    const sel = $("scenario");
    for (const s of sc.scenarios) {
      const o = document.createElement("option");
      o.value = s.name; o.textContent = `${s.name.replace("table-", "Table ")} (${s.map.obstacles.length} obstacles)`;
      sel.appendChild(o);
    }
    $("scenario-about").textContent = sc.scenarios.length ? sc.scenarios[0].paper_reports : "";
    const planner = $("planner");
    for (const name of config.planners) {
      const o = document.createElement("option");
      o.value = name; o.textContent = name.replace("_", " ");
      if (name === config.default_planner) o.selected = true;
      planner.appendChild(o);
    }
    $("speed-in").value = String(config.default_speed_mm_s);
    $("speed-in").max = String(config.max_speed_mm_s);
    if (config.auth_required) showToken(true);
    ["pause", "resume", "cancel"].forEach((id) => { $(id).disabled = true; });
    view.fit();
    connect();
    document.body.dataset.ready = "true";
  }

  window.dashboard = {
    /* viewport pixel {x, y} of the world point (x, y) mm: page.mouse.click(p.x, p.y) */
    worldToScreen: (x, y) => view.worldToClient(x, y),
    screenToWorld: (x, y) => view.clientToWorld(x, y),
    loadScenario,
    setGoal: (x, y) => setGoal(x, y),
    fit: () => view.fit(),
    view, chart,
    state: () => ({
      map: st.mapName, goal: st.goal, mission: st.mission, frames: st.frames, live: st.wsOpen,
      pose: st.pose, preview: st.preview && st.preview.status, trail: view.trail.length,
      view: { cx: view.cx, cy: view.cy, scale: view.scale },
    }),
  };

  init().catch((e) => say(`Start-up: ${e.message}`, "error"));
})();
