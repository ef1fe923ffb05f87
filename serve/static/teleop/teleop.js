// edgebc teleop page: one live drive per tab over the /ws/drive WebSocket (protocol: serve/teleop_ws.py).
// Plain script, no build step. The route comes from the query string (?town=t_junction&route_index=2,
// or start=x,y&goal=x,y, mode=policy), the token from the fragment (#token=...) or the form; neither
// the fragment nor the form's token is ever put in a URL the server sees.
"use strict";

const $ = (id) => document.getElementById(id);
const ACTIONS = ["forward", "left", "right", "stop"];
const KEYS = {
  ArrowUp: "forward", KeyW: "forward", ArrowLeft: "left", KeyA: "left",
  ArrowRight: "right", KeyD: "right", Space: "stop", ArrowDown: "stop", KeyS: "stop",
};
const MAP_SPAN_M = 60;

const teleop = {  // also read by the browser tests
  ws: null, ready: null, state: null, frames: 0, states: 0, mode: "human", estop: false, record: false,
  held: [], seq: 0, errors: [], frameTimes: [],
};
window.teleop = teleop;

function routeFromQuery() {
  const q = new URLSearchParams(location.search);
  const spec = {};
  if (q.get("town")) spec.town = q.get("town");
  for (const k of ["town_seed", "route_index"]) if (q.get(k) !== null && q.get(k) !== "") spec[k] = Number(q.get(k));
  for (const k of ["start", "goal"]) if (q.get(k)) spec[k] = q.get(k).split(",").map(Number);
  if (q.get("mode")) teleop.mode = q.get("mode");
  return spec;
}

function tokenFromFragment() {
  const h = new URLSearchParams(location.hash.slice(1));
  return h.get("token") || sessionStorage.getItem("edgebc-token") || "";
}

// ---------------------------------------------------------------------------- connection
function connect(spec) {
  if (teleop.ws) teleop.ws.close(1000, "new route");
  const token = $("setup").token.value || tokenFromFragment();
  if (token) sessionStorage.setItem("edgebc-token", token);
  const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws/drive`);
  ws.binaryType = "arraybuffer";
  teleop.ws = ws;
  setConn("connecting…", false);
  ws.onopen = () => {
    const hello = { type: "hello", mode: teleop.mode, ...spec };
    if (token) hello.token = token;
    ws.send(JSON.stringify(hello));
  };
  ws.onmessage = (ev) => (typeof ev.data === "string" ? onJSON(JSON.parse(ev.data)) : onFrame(ev.data));
  ws.onclose = (ev) => {
    if (teleop.ws !== ws) return;
    setConn("disconnected", false);
    if (ev.code === 1006 && !teleop.ready) explainRefusal();
    else if (ev.code === 4401) askForToken();
    else if (ev.reason && ev.code !== 1000 && $("message").hidden) showMessage(`drive closed: ${ev.reason}`);
  };
}

async function explainRefusal() {
  // A refused handshake reaches a browser as a bare close; the status endpoint says why it was likely refused.
  try {
    const s = await (await fetch("/teleop/status")).json();
    showMessage(s.drives >= s.max_drives
      ? `server busy: ${s.drives} of ${s.max_drives} drives running; close a tab or try later`
      : "could not open a drive (is this page served from the server's own address?)");
  } catch {
    showMessage("server unreachable");
  }
}

function askForToken() {
  sessionStorage.removeItem("edgebc-token");
  const setup = document.querySelector(".setup");
  setup.open = true;
  $("setup").token.focus();
}

function send(msg) {
  if (teleop.ws && teleop.ws.readyState === WebSocket.OPEN) teleop.ws.send(JSON.stringify(msg));
}

function setConn(text, on) {
  const el = $("conn");
  el.textContent = text;
  el.className = `pill ${on ? "on" : "off"}`;
}

function showMessage(text) {
  const el = $("message");
  el.textContent = text;
  el.hidden = !text;
}

// ------------------------------------------------------------------------------ messages
function onJSON(m) {
  if (m.type === "ready") {
    teleop.ready = m;
    setConn(`driving · episode ${m.episode}`, true);
    $("model").textContent = m.town.name ? `town ${m.town.name}` : `town seed ${m.town.seed}`;
    $("record").disabled = !m.recording_available;
    $("record").title = m.recording_available ? "" : "start edge-serve with --record-dir DIR to record";
    showMessage("");
  } else if (m.type === "state") {
    teleop.state = m;
    teleop.states += 1;
    renderState(m);
  } else if (m.type === "error") {
    teleop.errors.push(m);
    showMessage(m.error === "unauthorized"
      ? "this server needs a token: enter it under \u201croute & connection\u201d and press \u201cdrive this route\u201d"
      : `${m.error}: ${m.message}`);
  } else if (m.type === "ended") {
    showMessage(m.message || `drive ended (${m.reason})`);
  }
}

const frameCtx = $("frame").getContext("2d");
let frameImage = null;

function onFrame(buf) {
  const shape = teleop.ready ? teleop.ready.frame.shape : [64, 64];
  const [h, w] = shape;
  const px = new Uint8Array(buf);
  if (px.length !== h * w) return;
  if (!frameImage || frameImage.width !== w) {
    $("frame").width = w;
    $("frame").height = h;
    frameImage = frameCtx.createImageData(w, h);
  }
  const d = frameImage.data;
  for (let i = 0, j = 0; i < px.length; i += 1, j += 4) {
    d[j] = d[j + 1] = d[j + 2] = px[i];
    d[j + 3] = 255;
  }
  frameCtx.putImageData(frameImage, 0, 0);
  teleop.frames += 1;
  const now = performance.now();
  teleop.frameTimes.push(now);
  while (teleop.frameTimes.length > 20) teleop.frameTimes.shift();
  drawMap();
}

// ---------------------------------------------------------------------------------- view
function buildProbs() {
  const box = $("probs");
  for (const a of ACTIONS) {
    box.insertAdjacentHTML("beforeend",
      `<span>${a}</span><span class="bar" id="pb-${a}"><i style="width:0"></i></span><span id="pv-${a}">–</span>`);
  }
}

function renderState(s) {
  $("speed").textContent = (s.speed * 3.6).toFixed(1);
  $("completion").textContent = (100 * s.completion).toFixed(0);
  $("loop").textContent = s.loop_hz == null ? "–" : s.loop_hz.toFixed(1);
  $("collisions").textContent = s.collisions;
  $("red").textContent = s.infractions.red_light;
  $("stopsigns").textContent = s.infractions.stop_sign;
  $("offroad").textContent = s.off_road ? "YES" : "no";
  $("applied").textContent = s.applied;
  $("source").textContent = `by ${s.source}`;
  $("paction").textContent = s.policy.action;
  $("platency").textContent = `${s.policy.latency_ms.toFixed(2)} ms`;
  $("recorded").textContent = s.recorded_total;
  const top = s.policy.action;
  for (const a of ACTIONS) {
    const p = s.policy.probs[a];
    const bar = $(`pb-${a}`);
    bar.firstChild.style.width = `${(100 * p).toFixed(1)}%`;
    bar.classList.toggle("top", a === top);
    $(`pv-${a}`).textContent = p.toFixed(2);
  }
  if (s.done) setConn(`episode ended: ${s.termination} · press reset`, true);
  syncButtons();
}

const mapCtx = $("map").getContext("2d");
const LIGHT = { green: "#3fb950", yellow: "#d29922", red: "#f85149" };

function drawMap() {
  const r = teleop.ready, s = teleop.state;
  if (!r || !s) return;
  const c = $("map"), g = mapCtx, W = c.width, H = c.height;
  const ppm = W / MAP_SPAN_M, cx = s.pose.x, cy = s.pose.y;
  const P = ([x, y]) => [W / 2 + (x - cx) * ppm, H / 2 - (y - cy) * ppm];
  g.fillStyle = "#0b0d10";
  g.fillRect(0, 0, W, H);
  g.lineCap = "round";
  g.lineJoin = "round";
  for (const [pts, width] of r.town.roads) {
    g.strokeStyle = "#3a3f47";
    g.lineWidth = width * ppm;
    poly(g, pts.map(P), false);
    g.stroke();
  }
  g.fillStyle = "#5b4636";
  for (const b of r.town.buildings) { poly(g, b.map(P), true); g.fill(); }
  g.fillStyle = "#a0522d";
  for (const b of r.town.obstacles) { poly(g, b.map(P), true); g.fill(); }
  g.strokeStyle = "#4f8cff";
  g.lineWidth = 2;
  poly(g, r.route.map(P), false);
  g.stroke();
  const goal = P(r.route[r.route.length - 1]);
  g.fillStyle = "#4f8cff";
  g.beginPath(); g.arc(goal[0], goal[1], 5, 0, 2 * Math.PI); g.fill();
  r.town.lights.forEach((p, i) => dot(g, P(p), LIGHT[s.lights[i]] || "#888", 4));
  for (const p of r.town.stop_signs) dot(g, P(p), "#f85149", 3);
  // the scooter: a triangle at the centre pointing along its yaw
  const yaw = s.pose.yaw, L = 9, B = 5;
  g.save();
  g.translate(W / 2, H / 2);
  g.rotate(-yaw);
  g.fillStyle = s.estop ? "#f85149" : "#ffffff";
  g.beginPath(); g.moveTo(L, 0); g.lineTo(-L * 0.6, B); g.lineTo(-L * 0.6, -B); g.closePath(); g.fill();
  g.restore();
}

function poly(g, pts, closed) {
  g.beginPath();
  pts.forEach(([x, y], i) => (i ? g.lineTo(x, y) : g.moveTo(x, y)));
  if (closed) g.closePath();
}

function dot(g, [x, y], color, rad) {
  g.fillStyle = color;
  g.beginPath(); g.arc(x, y, rad, 0, 2 * Math.PI); g.fill();
}

function syncButtons() {
  document.querySelectorAll("[data-mode]").forEach((b) => b.setAttribute("aria-checked", String(b.dataset.mode === teleop.mode)));
  $("estop").setAttribute("aria-pressed", String(teleop.estop));
  $("estop").textContent = teleop.estop ? "E-STOP ON (release)" : "E-STOP";
  $("record").setAttribute("aria-pressed", String(teleop.record));
  const held = teleop.held[teleop.held.length - 1];
  document.querySelectorAll("[data-action]").forEach((b) => b.classList.toggle("held", b.dataset.action === held));
}

// -------------------------------------------------------------------------------- inputs
// The held actions, most recent last: releasing the newest key falls back to one still held.
function press(source, action) {
  teleop.held = teleop.held.filter((h) => h.source !== source);
  if (action) teleop.held.push({ source, action });
  sendInput();
}

function sendInput() {
  const top = teleop.held[teleop.held.length - 1];
  const action = top ? top.action : null;
  if (action === teleop.lastSent) return;
  teleop.lastSent = action;
  teleop.seq += 1;
  send({ type: "input", action, seq: teleop.seq });
  syncButtons();
}

function setEstop(on) {
  teleop.estop = on;
  send({ type: "estop", on });
  syncButtons();
}

function setMode(mode) {
  teleop.mode = mode;
  send({ type: "mode", mode });
  syncButtons();
}

document.addEventListener("keydown", (e) => {
  if (e.target.closest && e.target.closest("input, select")) return;
  if (e.code === "Escape") { setEstop(true); e.preventDefault(); return; }
  const a = KEYS[e.code];
  if (!a) return;
  e.preventDefault();
  if (!e.repeat) press(`key:${e.code}`, a);
});
document.addEventListener("keyup", (e) => {
  if (KEYS[e.code]) { press(`key:${e.code}`, null); e.preventDefault(); }
});
window.addEventListener("blur", () => { teleop.held = []; sendInput(); });  // a key released in another window

document.querySelectorAll("[data-action]").forEach((b) => {
  const src = `pad:${b.dataset.action}`;
  b.addEventListener("pointerdown", (e) => { b.setPointerCapture(e.pointerId); press(src, b.dataset.action); });
  for (const ev of ["pointerup", "pointercancel", "lostpointercapture"]) b.addEventListener(ev, () => press(src, null));
  b.addEventListener("contextmenu", (e) => e.preventDefault());
});
document.querySelectorAll("[data-mode]").forEach((b) => b.addEventListener("click", () => setMode(b.dataset.mode)));
$("estop").addEventListener("click", () => setEstop(!teleop.estop));
$("reset").addEventListener("click", () => send({ type: "reset" }));
$("record").addEventListener("click", () => {
  teleop.record = !teleop.record;
  send({ type: "record", on: teleop.record });
  syncButtons();
});
$("setup").addEventListener("submit", (e) => {
  e.preventDefault();
  const f = e.target, spec = {};
  if (f.town.value) spec.town = f.town.value;
  else spec.town_seed = Number(f.town_seed.value);
  spec.route_index = Number(f.route_index.value);
  teleop.ready = null;
  connect(spec);
});

// Gamepad (standard mapping): left stick or d-pad steers, A / right trigger = forward, B = stop, Start = e-stop.
function pollGamepad() {
  const pads = navigator.getGamepads ? navigator.getGamepads() : [];
  for (const gp of pads) {
    if (!gp) continue;
    const b = (i) => gp.buttons[i] && gp.buttons[i].pressed;
    const x = gp.axes[0] || 0;
    let a = null;
    if (b(14) || x < -0.5) a = "left";
    else if (b(15) || x > 0.5) a = "right";
    else if (b(1) || b(13)) a = "stop";
    else if (b(0) || b(7) || b(12) || (gp.axes[1] || 0) < -0.5) a = "forward";
    press(`pad${gp.index}`, a);
    if (b(9) && !teleop.padStart) setEstop(!teleop.estop);
    teleop.padStart = b(9);
  }
  requestAnimationFrame(pollGamepad);
}

// ---------------------------------------------------------------------------------- start
buildProbs();
(() => {
  const spec = routeFromQuery();
  const f = $("setup");
  if (spec.town) f.town.value = spec.town;
  if (spec.town_seed !== undefined) f.town_seed.value = spec.town_seed;
  if (spec.route_index !== undefined) f.route_index.value = spec.route_index;
  syncButtons();
  connect(spec);
  window.addEventListener("gamepadconnected", () => requestAnimationFrame(pollGamepad), { once: true });
})();
