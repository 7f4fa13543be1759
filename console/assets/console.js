// The console page: reads the run's token from the URL's fragment (never
// sent to the server in the URL), asks /api/state once for the history,
// then draws each update the console streams (/api/events).
"use strict";

const token = new URLSearchParams(location.hash.slice(1)).get("token");
const auth = { Authorization: "Bearer " + token };
const $ = (id) => document.getElementById(id);
const samples = [];
const HISTORY_S = 60;
let updates = 0;
let workspace = null;

function notice(text) {
  const n = $("notice");
  n.textContent = text;
  n.hidden = !text;
}

async function get(path) {
  const r = await fetch(path, { headers: auth, cache: "no-store" });
  if (!r.ok) throw new Error(path + ": " + r.status + " " + (await r.text()));
  return r.json();
}

async function act(path, what) {
  try {
    const r = await fetch(path, { method: "POST", headers: auth });
    const body = await r.json().catch(() => ({}));
    notice(r.ok ? what + ": " + JSON.stringify(body) : what + " failed: " + (body.error || r.status));
  } catch (e) {
    notice(what + " failed: " + e);
  }
}

$("estop").onclick = () => act("/api/estop", "E-STOP");
$("stop").onclick = () => {
  if (confirm("Stop the run? Every stage stops; the records are kept.")) act("/api/stop", "Stop run");
};

function drawProjection(canvas, p, mark) {
  const ctx = canvas.getContext("2d");
  // Pixels of p.pixel_mm: keep the aspect, fill the canvas.
  const wmm = p.width * p.pixel_mm[0], hmm = p.height * p.pixel_mm[1];
  const scale = Math.min(canvas.width / wmm, canvas.height / hmm);
  const img = ctx.createImageData(p.width, p.height);
  for (let i = 0; i < p.pixels.length; i++) {
    const v = p.pixels[i];
    img.data[4 * i] = v; img.data[4 * i + 1] = v; img.data[4 * i + 2] = v; img.data[4 * i + 3] = 255;
  }
  const off = document.createElement("canvas");
  off.width = p.width; off.height = p.height;
  off.getContext("2d").putImageData(img, 0, 0);
  ctx.imageSmoothingEnabled = false;
  ctx.fillStyle = "#000";
  ctx.fillRect(0, 0, canvas.width, canvas.height);
  ctx.drawImage(off, 0, 0, wmm * scale, hmm * scale);
  if (mark) {
    // The estimate, in voxels of this projection's axes (voxel centres).
    const x = (mark[0] + 0.5) * p.pixel_mm[0] * scale, y = (mark[1] + 0.5) * p.pixel_mm[1] * scale;
    ctx.strokeStyle = "#0f0"; ctx.lineWidth = 1.5;
    ctx.beginPath(); ctx.moveTo(x - 8, y); ctx.lineTo(x + 8, y); ctx.moveTo(x, y - 8); ctx.lineTo(x, y + 8); ctx.stroke();
  }
}

function drawArm(canvas, arm, axes, flipV) {
  const ctx = canvas.getContext("2d");
  ctx.fillStyle = "#000"; ctx.fillRect(0, 0, canvas.width, canvas.height);
  if (!workspace) return;
  const c = workspace.centre_mm, h = workspace.half_mm;
  const [a, b] = axes;
  const span = 1.3 * Math.max(h[a], h[b]);
  const scale = canvas.width / (2 * span);
  const px = (v, axis) => canvas.width / 2 + (v - c[axis]) * scale;
  const py = (v, axis) => canvas.height / 2 + (flipV ? -1 : 1) * (v - c[axis]) * scale;
  ctx.strokeStyle = "#4a4"; ctx.lineWidth = 2;
  ctx.strokeRect(px(c[a] - h[a], a), py(c[b] + (flipV ? h[b] : -h[b]), b), 2 * h[a] * scale, 2 * h[b] * scale);
  if (!arm) return;
  const cmd = arm.commanded_mm, pos = arm.position_mm;
  ctx.fillStyle = "#888";
  ctx.beginPath(); ctx.arc(px(cmd[a], a), py(cmd[b], b), 3, 0, 7); ctx.fill();
  ctx.fillStyle = arm.state === "EmergencyStop" || arm.state === "PowerCut" ? "#f33" : "#3cf";
  ctx.beginPath(); ctx.arc(px(pos[a], a), py(pos[b], b), 5, 0, 7); ctx.fill();
}

function drawPlot(canvas, series, colours) {
  const ctx = canvas.getContext("2d");
  ctx.fillStyle = "#000"; ctx.fillRect(0, 0, canvas.width, canvas.height);
  const now = samples.length ? samples[samples.length - 1].t_s : 0;
  // The window grows to a minute from the first sample, so a young run fills it.
  const span = Math.min(HISTORY_S, Math.max(10, now - (samples.length ? samples[0].t_s : now)));
  let lo = Infinity, hi = -Infinity;
  for (const s of series) for (const [, v] of s) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
  if (!isFinite(lo)) return;
  if (hi - lo < 1e-6) { hi += 0.5e-3; lo -= 0.5e-3; }
  const pad = 0.1 * (hi - lo); lo -= pad; hi += pad;
  const x = (t) => canvas.width * (1 - (now - t) / span);
  const y = (v) => canvas.height * (1 - (v - lo) / (hi - lo));
  ctx.strokeStyle = "#333"; ctx.beginPath(); ctx.moveTo(0, y(0)); ctx.lineTo(canvas.width, y(0)); ctx.stroke();
  series.forEach((s, i) => {
    ctx.strokeStyle = colours[i]; ctx.lineWidth = 1.2; ctx.beginPath();
    s.forEach(([t, v], j) => (j ? ctx.lineTo(x(t), y(v)) : ctx.moveTo(x(t), y(v))));
    ctx.stroke();
  });
  ctx.fillStyle = "#aaa"; ctx.font = "11px monospace";
  ctx.fillText(hi.toPrecision(3), 2, 11); ctx.fillText(lo.toPrecision(3), 2, canvas.height - 3);
}

const XYZ = ["#f66", "#6f6", "#69f"];
function drawPlots() {
  const axis = (key, a) => samples.filter((s) => s[key]).map((s) => [s.t_s, s[key][a]]);
  drawPlot($("plot-displacement"), [0, 1, 2].map((a) => axis("displacement_mm", a)), XYZ);
  const hasTruth = samples.some((s) => s.residual_mm);
  $("residual-caption").textContent = hasTruth ? "residual, mm (x y z; from the simulator's truth)" : "residual: this run has no truth";
  drawPlot($("plot-residual"), [0, 1, 2].map((a) => axis("residual_mm", a)), XYZ);
  drawPlot($("plot-latency"), [samples.filter((s) => s.latency_ms != null).map((s) => [s.t_s, s.latency_ms])], ["#fc6"]);
  drawPlot($("plot-processed"), [samples.map((s) => [s.t_s, s.processed_hz])], ["#ccc"]);
}

function addSample(s) {
  if (!s || (samples.length && samples[samples.length - 1].t_s >= s.t_s)) return;
  samples.push(s);
  while (samples.length && s.t_s - samples[0].t_s > HISTORY_S) samples.shift();
}

function showSupervisor(sup) {
  if (!sup || !sup.stages) return;
  if (sup.safety && sup.safety.workspace) workspace = sup.safety.workspace;
  const cpu = (sup.cpu && sup.cpu.stages) || {};
  const body = $("stages").tBodies[0];
  body.replaceChildren(...sup.stages.map((s) => {
    const tr = document.createElement("tr");
    const state = s.down ? "down" : s.restart_pending ? "restarting" : s.ready ? "running" : s.running ? "starting" : "ended";
    const share = cpu[s.stage] && cpu[s.stage].share != null ? (100 * cpu[s.stage].share).toFixed(1) + " %" : "";
    for (const [text, cls] of [[s.stage], [state, s.down ? "down" : ""], [s.restarts], [share]]) {
      const td = document.createElement("td");
      td.textContent = text; if (cls) td.className = cls; tr.appendChild(td);
    }
    return tr;
  }));
  const f = sup.frames || {};
  $("run").textContent = (sup.run_dir || "") + "  frame " + (f.last_estimated ?? "–");
}

function showEvents(events) {
  const list = $("events");
  for (const e of events) {
    const li = document.createElement("li");
    li.className = e.level;
    const when = new Date(e.unix_ms).toLocaleTimeString();
    li.textContent = `${when} ${e.stage}: ${e.cause} → ${e.action}: ${e.outcome}` + (e.source ? ` (from the ${e.source})` : "");
    list.prepend(li);
  }
  while (list.children.length > 200) list.lastChild.remove();
}

function show(u) {
  updates++;
  if (u.volume) {
    const m = u.volume.estimate_voxel;
    const [top, front, side] = u.volume.projections;
    drawProjection($("mip-top"), top, m && [m[0], m[1]]);
    drawProjection($("mip-front"), front, m && [m[0], m[2]]);
    drawProjection($("mip-side"), side, m && [m[1], m[2]]);
    // Acquisition to this drawing: the volume's age when the console
    // answered, plus the time since (the same machine's clock).
    const drawnAfterMs = u.volume.age_ms + Math.max(0, Date.now() - u.sent_unix_ms);
    $("volume-info").textContent = `frame ${u.volume.frame}, drawn ${drawnAfterMs.toFixed(1)} ms after acquisition`;
    $("volume-info").dataset.latencyMs = drawnAfterMs;
    $("volume-info").dataset.frame = u.volume.frame;
  }
  if (u.estimate) {
    const d = u.estimate.displacement_mm.map((v) => v.toFixed(3).padStart(7)).join(" ");
    $("estimate").textContent = `estimate frame ${u.estimate.frame}: displacement ${d} mm, confidence ${u.estimate.confidence.toFixed(3)}, ${u.estimate.status}`;
  }
  if (u.arm) {
    const p = u.arm.position_mm.map((v) => v.toFixed(2).padStart(8)).join(" ");
    const speed = Math.hypot(...u.arm.velocity_mm_s);
    $("arm").textContent = `arm at ${p} mm, ${speed.toFixed(1)} mm/s`;
    const badge = $("arm-state");
    badge.textContent = "arm: " + u.arm.state;
    badge.className = "badge " + (["Standby", "Moving", "Stopping"].includes(u.arm.state) ? "ok" : "alarm");
  }
  showSupervisor(u.supervisor);
  drawArm($("arm-top"), u.arm, [0, 1], true);
  drawArm($("arm-side"), u.arm, [0, 2], false);
  addSample(u.sample);
  drawPlots();
  if (u.events && u.events.length) showEvents(u.events);
  $("footer").textContent = `${updates} updates; token ${token.slice(0, 4)}…`;
}

// Server-sent events read through fetch, which (unlike EventSource) can
// send the token in a header; one `data:` line of JSON per update.
async function stream() {
  const r = await fetch("/api/events", { headers: auth, cache: "no-store" });
  if (!r.ok) throw new Error("/api/events: " + r.status + " " + (await r.text()));
  // Each stream starts with the events the console keeps.
  $("events").replaceChildren();
  const reader = r.body.getReader();
  const decoder = new TextDecoder();
  let text = "";
  for (;;) {
    const { value, done } = await reader.read();
    if (done) throw new Error("the console closed the stream");
    text += decoder.decode(value, { stream: true });
    let end;
    while ((end = text.indexOf("\n\n")) >= 0) {
      const event = text.slice(0, end);
      text = text.slice(end + 2);
      const data = event.split("\n").filter((l) => l.startsWith("data: ")).map((l) => l.slice(6)).join("\n");
      if (data) { show(JSON.parse(data)); notice(""); }
    }
  }
}

async function loop() {
  // A restarted console keeps its address and token: reconnect.
  for (;;) {
    try {
      await stream();
    } catch (e) {
      notice("no data from the console (" + e.message + "); trying again");
    }
    await new Promise((r) => setTimeout(r, 1000));
  }
}

async function start() {
  if (!token) {
    notice("no token in the address: open the URL the supervisor printed (it ends in #token=...), or take it from the run folder's console.json");
    return;
  }
  try {
    const state = await get("/api/state");
    (state.samples || []).forEach(addSample);
    showSupervisor(state.supervisor);
  } catch (e) {
    notice("the console refused: " + e.message);
    return;
  }
  loop();
}
start();
