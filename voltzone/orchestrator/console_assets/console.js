"use strict";
// The console's page: draws the grid, the steps of the chosen run and, on a click, why a device moved.
const ZONE_COLOURS = ["#8e44ad", "#e67e22", "#16a085", "#c0392b", "#2c3e50", "#d35400", "#27ae60", "#7f8c8d"];
const NS = "http://www.w3.org/2000/svg";
const state = { grid: null, runs: {}, run: null, step: 0, health: null };

function el(tag, attrs, parent) {
  const e = document.createElementNS(NS, tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (parent) parent.appendChild(e);
  return e;
}

function colour(v, bus) {
  if (v === undefined) return "#bbb";
  if (v < bus.vmin_kv - 0.1) return "#3b6fd8";
  if (v > bus.vmax_kv + 0.1) return "#d8473b";
  return "#3aa655";
}

function drawGrid() {
  const svg = document.getElementById("diagram");
  svg.innerHTML = "";
  const at = Object.fromEntries(state.grid.buses.map(b => [b.id, b]));
  const r = Math.max(0.004, Math.min(0.02, 0.3 / Math.sqrt(state.grid.buses.length)));
  for (const [f, t] of state.grid.branches) {
    el("line", { class: "branch", x1: at[f].x, y1: at[f].y, x2: at[t].x, y2: at[t].y }, svg);
  }
  for (const b of state.grid.buses) {
    const c = el("circle", { class: "bus", id: "bus-" + b.id, cx: b.x, cy: b.y, r: r,
      stroke: b.zone >= 0 ? ZONE_COLOURS[b.zone % ZONE_COLOURS.length] : "#555", fill: "#bbb" }, svg);
    el("title", {}, c).textContent = b.name + " (bus " + b.id + ", zone " + b.zone + ")";
    if (state.grid.buses.length <= 60) {
      el("text", { class: "label", x: b.x + r * 1.3, y: b.y }, svg).textContent = b.name;
    }
  }
  document.getElementById("case").textContent = state.grid.case + ", " + state.grid.buses.length + " buses";
}

function records() { return state.runs[state.run] || []; }

function showTimeline() {
  const ol = document.getElementById("timeline");
  ol.innerHTML = "";
  records().forEach((r, k) => {
    const li = document.createElement("li");
    li.textContent = String(k + 1);
    li.id = "step-" + (k + 1);
    if (r.max_violation_kv === null || r.max_violation_kv > 0.1 || r.status !== "optimal") li.classList.add("bad");
    if (k === state.step) li.classList.add("current");
    li.onclick = () => { state.step = k; showTimeline(); showStep(); };
    ol.appendChild(li);
  });
}

function moveText(m) {
  return m.device === "bank" ? "bank at bus " + m.bus + ": step " + m.from + " \u2192 " + m.to
    : "SVC at bus " + m.bus + ": " + m.from.toFixed(1) + " \u2192 " + m.to.toFixed(1) + " MVAr";
}

function reasonText(m) {
  if (m.saved === null || m.saved === undefined) return m.note || "";
  const lines = [];
  lines.push(m.band.length ? "keeps in the band: " + m.band.map(b => "bus " + b.bus + " (" +
    b.without_kv.toFixed(1) + " kV without)").join(", ") : "no bus leaves the band without it");
  lines.push("saves " + m.saved.toFixed(3) + " against holding it");
  const terms = Object.entries(m.saved_by || {}).filter(([, v]) => Math.abs(v) >= 5e-4)
    .sort((a, b) => Math.abs(b[1]) - Math.abs(a[1]));
  if (terms.length) lines.push("  by term: " + terms.map(([k, v]) => k + " " + (v >= 0 ? "+" : "") + v.toFixed(3)).join(", "));
  if (m.next_best) {
    const more = m.next_best.costs_more;
    lines.push("next best: " + (m.device === "bank" ? "step " : "") + m.next_best.to + ", " +
      (more >= 0 ? "costs " + more.toFixed(3) + " more" : "would have cost " + (-more).toFixed(3) + " less"));
  }
  return lines.join("\n");
}

function showStep() {
  const r = records()[state.step];
  document.querySelectorAll("circle.bus").forEach(c => c.classList.remove("moved"));
  const moves = document.getElementById("moves");
  moves.innerHTML = "";
  document.getElementById("reason").textContent = "Click a switching.";
  if (!r) { document.getElementById("step-title").textContent = "Step"; showHealth(); return; }
  document.getElementById("step-title").textContent = "Step " + (state.step + 1);
  const kv = r.max_violation_kv === null ? "unbounded (the plant collapsed)" : r.max_violation_kv.toFixed(3) + " kV";
  document.getElementById("step-summary").textContent = r.status + ", " + r.switches + " switchings, largest violation " +
    kv + ", objective at the plant " + (r.grid_objective === null ? "n/a" : r.grid_objective.toFixed(4));
  for (const b of state.grid.buses) {
    const c = document.getElementById("bus-" + b.id);
    c.setAttribute("fill", colour(r.plant_v_kv[String(b.id)], b));
  }
  if (Object.keys(r.plant_v_kv).length !== state.grid.buses.length) {
    document.getElementById("step-summary").textContent += " \u2014 this run's buses are not the grid drawn: give " +
      "the console its --case";
  }
  const ex = r.explanations || { moves: [] };
  ex.moves.forEach((m, i) => {
    const li = document.createElement("li");
    li.textContent = moveText(m);
    li.className = "move";
    li.onclick = () => {
      document.querySelectorAll("#moves li").forEach(x => x.classList.remove("current"));
      li.classList.add("current");
      document.getElementById("reason").textContent = reasonText(m);
    };
    moves.appendChild(li);
    const c = document.getElementById("bus-" + m.bus);
    if (c) c.classList.add("moved");
  });
  if (!ex.moves.length) moves.innerHTML = "<li>nothing switched</li>";
  const [shown, moved] = ex.explained_moves || [0, 0];
  if (moved > shown) {
    const li = document.createElement("li");
    li.textContent = "(" + (moved - shown) + " more moves not explained: the bank switchings come first, then the largest SVC moves)";
    moves.appendChild(li);
  }
  showHealth();
}

function cell(tr, text) {
  const td = document.createElement("td");
  td.textContent = text === null || text === undefined ? "\u2013" : String(text);
  tr.appendChild(td);
  return td;
}

// The agents' health: as heard on the bus now (live), else as the chosen step's record holds it.
function showHealth() {
  const body = document.querySelector("#agents tbody");
  const note = document.getElementById("agents-note");
  body.innerHTML = "";
  const r = records()[state.step];
  const live = state.health;
  const zones = live ? live.zones : (r && r.extra && r.extra.zones_health) || null;
  if (!zones) {
    note.textContent = r ? "one controller decided this run: no zone agents" : "no step yet";
    return;
  }
  const decidedBy = (!live && r && r.extra && r.extra.decided_by) || {};
  for (const [z, h] of Object.entries(zones)) {
    const tr = document.createElement("tr");
    tr.id = "agent-" + z;
    if (!h.alive) tr.classList.add("down");
    cell(tr, z).style.color = ZONE_COLOURS[Number(z) % ZONE_COLOURS.length];
    cell(tr, h.alive ? "yes" : "no");
    cell(tr, h.heartbeat_age_s === null ? null : h.heartbeat_age_s.toFixed(1) + " s ago");
    cell(tr, live ? (h.step === null ? null : h.step + 1) : state.step + 1);
    cell(tr, h.round);
    cell(tr, h.phase);
    cell(tr, h.stop ? h.stop + (decidedBy[z] && decidedBy[z] !== "agent" ? " (" + decidedBy[z] + ")" : "") :
      (decidedBy[z] ? "decided by " + decidedBy[z] : null));
    body.appendChild(tr);
  }
  note.textContent = live ? "heard on the bus" + (live.run ? " (run " + live.run + ")" : "") +
    (live.ended ? ", the run has ended" : "") : "at the end of step " + (state.step + 1);
}

function chooseRun(name) {
  state.run = name;
  state.step = Math.max(0, records().length - 1);
  showTimeline();
  showStep();
}

async function start() {
  state.grid = await (await fetch("/api/grid")).json();
  drawGrid();
  const doc = await (await fetch("/api/steps")).json();
  state.runs = doc.runs;
  const select = document.getElementById("run");
  for (const name of Object.keys(state.runs)) {
    const o = document.createElement("option");
    o.value = name; o.textContent = name;
    select.appendChild(o);
  }
  select.onchange = () => chooseRun(select.value);
  if (doc.bus) state.health = await (await fetch("/api/health")).json();
  chooseRun(Object.keys(state.runs)[0]);
  if (doc.live) {
    document.getElementById("live").textContent = doc.bus ? "live (bus)" : "live";
    const liveRun = Object.keys(state.runs)[0];
    const events = new EventSource("/api/events?after=" + (state.runs[liveRun] || []).length);
    events.onmessage = (e) => {
      const msg = JSON.parse(e.data);
      (state.runs[msg.run] = state.runs[msg.run] || []).push(msg.record);
      if (msg.run === state.run) { state.step = records().length - 1; showTimeline(); showStep(); }
    };
    events.addEventListener("health", (e) => { state.health = JSON.parse(e.data); showHealth(); });
  }
  document.body.dataset.ready = "yes";
}

start();
