// The dashboard's page: /api/run once, then /api/stream's frames (ops/live/dashboard.py documents both).
"use strict";

const COLOURS = { learning: "#2ca02c", avoiding: "#d62728", holding: "#ff7f0e", gone: "#bbbbbb" };
const GROUPS = ["#1f77b4", "#9467bd", "#8c564b", "#e377c2", "#17becf"];
const ROBOT_RADIUS = 0.055; // m, the GRITSBot-X's half diameter
const token = new URLSearchParams(window.location.search).get("token");
let run = null;

const $ = (id) => document.getElementById(id);
const fmt = (v, digits = 3) => (v === null || v === undefined ? "-" : typeof v === "number" ? +v.toFixed(digits) : v);

// One arena per site, in a grid (a robot's pose is in its own arena's frame); one site: the whole canvas.
function drawArena(frame) {
  const canvas = $("arena"), ctx = canvas.getContext("2d");
  const columns = Math.ceil(Math.sqrt(run.tracks.length)), rows = Math.ceil(run.tracks.length / columns);
  const width = canvas.width / columns, height = canvas.height / rows;
  const ticks = Object.fromEntries((frame.sites || []).map((s) => [s.site, s.tick]));
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  canvas.dataset.sites = run.tracks.length;
  if (run.tracks.length > 1) canvas.setAttribute("aria-label", `the arenas of ${run.tracks.length} sites, each its track and robots`);
  run.tracks.forEach((track, site) => {
    const robots = frame.robots.filter((robot) => (robot.site || 0) === site);
    const label = run.tracks.length > 1 ? `site ${site}   tick ${fmt(ticks[site])}` : null;
    drawSite(ctx, track, robots, (site % columns) * width, Math.floor(site / columns) * height, width, height, label);
  });
  $("robots").replaceChildren(...frame.robots.map((robot) => {
    const item = document.createElement("li");
    item.dataset.id = robot.id; item.dataset.state = robot.state; item.className = robot.state;
    item.textContent = `${robot.id} ${robot.state}`;
    return item;
  }));
}

function drawSite(ctx, track, robots, left, top, width, height, label) {
  const [xMin, xMax, yMin, yMax] = run.arena, margin = 0.08;
  const scale = Math.min(width / (xMax - xMin + 2 * margin), height / (yMax - yMin + 2 * margin));
  const px = (x) => left + (x - xMin + margin) * scale, py = (y) => top + height - (y - yMin + margin) * scale;
  ctx.strokeStyle = "#000"; ctx.lineWidth = 1.5;
  ctx.strokeRect(px(xMin), py(yMax), (xMax - xMin) * scale, (yMax - yMin) * scale);
  if (label) { ctx.fillStyle = "#000"; ctx.font = "11px sans-serif"; ctx.fillText(label, px(xMin) + 4, py(yMax) + 13); }
  const ring = new Path2D();
  for (const border of [track.outer, track.inner]) {
    border.forEach(([x, y], i) => (i ? ring.lineTo(px(x), py(y)) : ring.moveTo(px(x), py(y))));
    ring.closePath();
  }
  ctx.fillStyle = "#e8e8e8"; ctx.fill(ring, "evenodd");
  ctx.strokeStyle = "#555"; ctx.lineWidth = 1.2; ctx.stroke(ring);
  for (const robot of robots) {
    const [x, y, theta] = robot.pose, r = ROBOT_RADIUS * scale;
    ctx.beginPath(); ctx.arc(px(x), py(y), r, 0, 2 * Math.PI);
    ctx.fillStyle = COLOURS[robot.state]; ctx.fill();
    if (robot.group !== null) { ctx.lineWidth = 2.5; ctx.strokeStyle = GROUPS[robot.group % GROUPS.length]; ctx.stroke(); }
    ctx.beginPath(); ctx.moveTo(px(x), py(y)); // the heading
    ctx.lineTo(px(x + 1.8 * ROBOT_RADIUS * Math.cos(theta)), py(y + 1.8 * ROBOT_RADIUS * Math.sin(theta)));
    ctx.strokeStyle = "#000"; ctx.lineWidth = 1.5; ctx.stroke();
    ctx.fillStyle = "#000"; ctx.font = "11px sans-serif"; ctx.fillText(robot.id, px(x) + r + 2, py(y) - r);
  }
}

function drawCurve(id, ticks, values, label, yRange) {
  const canvas = $(id), ctx = canvas.getContext("2d"), w = canvas.width, h = canvas.height, pad = 32;
  const points = ticks.map((t, i) => [t, values[i]]).filter(([, v]) => v !== null);
  canvas.dataset.points = String(points.length);
  ctx.clearRect(0, 0, w, h);
  ctx.fillStyle = "#000"; ctx.font = "12px sans-serif"; ctx.fillText(label, pad, 14);
  if (points.length < 2) return;
  const t0 = points[0][0], t1 = points[points.length - 1][0];
  const lo = yRange ? yRange[0] : Math.min(...points.map((p) => p[1]));
  const hi = yRange ? yRange[1] : Math.max(...points.map((p) => p[1]));
  const x = (t) => pad + ((t - t0) / Math.max(1, t1 - t0)) * (w - pad - 8);
  const y = (v) => h - pad + 10 - ((v - lo) / Math.max(1e-9, hi - lo)) * (h - pad - 16);
  ctx.strokeStyle = "#ccc"; ctx.lineWidth = 1; ctx.strokeRect(pad, 20, w - pad - 8, h - pad - 10);
  ctx.fillStyle = "#666"; ctx.font = "10px sans-serif";
  ctx.fillText(fmt(hi, 2), 2, 26); ctx.fillText(fmt(lo, 2), 2, h - pad + 10);
  ctx.fillText(`tick ${t0}`, pad, h - 6); ctx.fillText(`${t1}`, w - 60, h - 6);
  ctx.beginPath(); points.forEach(([t, v], i) => (i ? ctx.lineTo(x(t), y(v)) : ctx.moveTo(x(t), y(v))));
  ctx.strokeStyle = "#1f77b4"; ctx.lineWidth = 1.5; ctx.stroke();
}

function controlButton(op, node) {
  const button = document.createElement("button");
  button.type = "button"; button.textContent = op; button.onclick = () => control(op, node);
  return button;
}

function drawMembers(frame) {
  const rows = frame.members.map((m) => {
    const row = document.createElement("tr");
    row.dataset.id = m.id; row.dataset.alive = String(m.alive); if (!m.alive) row.className = "dead";
    const cells = [m.role, m.id, m.pid, m.tick, fmt(m.ticks_per_s, 1), fmt(m.msgs_in_per_s, 1), fmt(m.msgs_out_per_s, 1),
      m.rejected, (m.dropped_in ?? 0) + (m.dropped_out ?? 0), m.alive ? "yes" : "NO"];
    for (const value of cells) { const cell = document.createElement("td"); cell.textContent = fmt(value); row.append(cell); }
    if (run.control) {
      const cell = document.createElement("td");
      if (m.role !== "launcher") for (const op of ["kill", "stop", "cont"]) cell.append(controlButton(op, m.id));
      row.append(cell);
    }
    return row;
  });
  $("members").tBodies[0].replaceChildren(...rows);
}

function drawFaults(frame) {
  const items = frame.faults.map((f) => {
    const item = document.createElement("li");
    item.textContent = `${f.op} ${JSON.stringify(f.args)}`;
    return item;
  });
  if (frame.partition.length) {
    const item = document.createElement("li");
    item.textContent = `partition: ${frame.partition.map((g) => g.join(",")).join(" | ")}`;
    items.unshift(item);
  }
  if (!items.length) { const none = document.createElement("li"); none.textContent = "none"; items.push(none); }
  $("faults").replaceChildren(...items);
}

function show(frame) {
  if (!frame || !frame.robots) return;
  $("tick").textContent = fmt(frame.tick); $("rate").textContent = fmt(frame.ticks_per_s, 1);
  $("mcr").textContent = fmt(frame.mcr); $("srp").textContent = frame.srp === null ? "-" : `${fmt(frame.srp, 1)} %`;
  $("agents").textContent = frame.swarm ? frame.swarm.agents : "-";
  drawArena(frame); drawMembers(frame); drawFaults(frame);
  drawCurve("curve-mcr", frame.curves.tick, frame.curves.mcr, "MCR (world, mean reward since its last report)");
  drawCurve("curve-srp", frame.curves.tick, frame.curves.srp, "SRP (%, eq. 5 between the world's reports)", [0, 100]);
}

async function control(op, node) {
  const response = await fetch("api/control", {
    method: "POST", headers: { "Content-Type": "application/json", Authorization: `Bearer ${token}` },
    body: JSON.stringify({ op, id: node }),
  });
  let answer;
  try { answer = await response.json(); } catch { answer = { ok: false, error: `HTTP ${response.status}` }; }
  $("control-result").textContent = answer.ok ? `${op} ${node ?? ""}: done` : `${op}: ${answer.error}`;
}

async function start() {
  run = await (await fetch("api/run")).json();
  $("run-id").textContent = run.run_id;
  $("config").textContent = JSON.stringify(run.config, null, 2);
  if (run.control) {
    $("controls").hidden = false;
    document.querySelector(".control-col").hidden = false;
    $("footer-control").textContent = token ? "control on" : "control on, but this URL has no ?token=";
    $("spawn").onclick = () => control("spawn", null);
    $("heal").onclick = () => control("heal", null);
  }
  const stream = new EventSource("api/stream");
  stream.addEventListener("frame", (event) => {
    $("status").textContent = "live"; $("status").className = "status live";
    show(JSON.parse(event.data));
  });
  stream.onerror = () => { $("status").textContent = "lost, retrying"; $("status").className = "status lost"; };
}

start();
