// CDC-MAPF dashboard: plain JS, no build step. Talks to the same REST API as `cdc exp` / `cdc sweep`.
"use strict";

const $ = (sel) => document.querySelector(sel);
const state = { offset: 0, limit: 20, selected: null, source: null, map: null, mapCanvas: null, series: [],
                frames: 0, selectedSweep: null };
const TERMINAL = new Set(["completed", "failed", "stopped", "interrupted"]);

// The API token (when the control plane has one): asked for once, kept for this tab only.
function token() { return sessionStorage.getItem("cdc_token") || ""; }
function authHeaders(extra) {
  const h = Object.assign({}, extra || {});
  if (token()) h["Authorization"] = "Bearer " + token();
  return h;
}
function askToken() { $("#token-box").hidden = false; $("#token").focus(); }

async function api(method, path, body) {
  const headers = authHeaders(body !== undefined ? { "Content-Type": "application/json" } : {});
  const r = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  if (r.status === 401) askToken();
  let data = null;
  const ct = r.headers.get("content-type") || "";
  if (ct.includes("json")) data = await r.json();
  if (!r.ok) {
    const err = new Error((data && data.detail) || r.statusText);
    err.status = r.status;
    throw err;
  }
  return data;
}

function esc(s) {
  return String(s ?? "").replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" }[c]));
}

// ---- the submit form ------------------------------------------------------------------------
async function loadOptions() {
  try {
    const m = await api("GET", "/maps");
    $("#maps-list").innerHTML = m.maps.map((n) => `<option value="${esc(n)}">`).join("");
    const c = await api("GET", "/controllers");
    $("#f-controller").innerHTML = c.controllers.map((x) => `<option>${esc(x.name)}</option>`).join("");
    $("#f-mode").innerHTML = c.modes.map((x) => `<option>${esc(x)}</option>`).join("");
    const h = await api("GET", "/health");
    $("#health").textContent = `K=${h.max_parallel} · schema v${h.schema_version}` + (h.auth ? " · token required" : "");
    if (h.auth && !token()) askToken();
  } catch (e) { console.warn(e); }
}

function formConfig() {
  const f = $("#submit-form");
  const num = (n) => Number(f.elements[n].value);
  return { map: f.elements.map.value.trim(), agents: num("agents"), steps: num("steps"), seed: num("seed"),
           controller: f.elements.controller.value, mode: f.elements.mode.value, rch: num("rch"),
           tpkt: num("tpkt"), lockstep: f.elements.lockstep.checked };
}

async function onSubmit(ev) {
  ev.preventDefault();
  const msg = $("#submit-msg");
  msg.className = "msg"; msg.textContent = "submitting…";
  try {
    const e = await api("POST", "/experiments", formConfig());
    msg.className = "msg ok"; msg.textContent = `submitted ${e.id}`;
    await refreshExperiments();
    select(e.id);
  } catch (e) {
    msg.className = "msg err"; msg.textContent = e.message;
  }
}

// ---- lists -----------------------------------------------------------------------------------
function statusTag(s) { return `<span class="status ${esc(s)}">${esc(s)}</span>`; }

async function refreshExperiments() {
  const st = $("#filter-status").value;
  const q = new URLSearchParams({ limit: state.limit, offset: state.offset });
  if (st) q.set("status", st);
  let data;
  try { data = await api("GET", "/experiments?" + q); } catch (e) { return; }
  $("#exp-total").textContent = `(${data.total})`;
  const last = Math.min(data.offset + data.items.length, data.total);
  $("#page").textContent = data.total ? `${data.offset + 1}–${last} of ${data.total}` : "none";
  const rows = data.items.map((e) => {
    const c = e.config || {};
    const pct = Math.round(100 * (e.progress.fraction || 0));
    const canStop = !TERMINAL.has(e.status);
    return `<tr data-id="${esc(e.id)}" class="${e.id === state.selected ? "selected" : ""}">
      <td>${esc(e.id)}${e.sweep_id ? ` <span class="muted">${esc(e.sweep_id)}</span>` : ""}</td>
      <td>${statusTag(e.status)}</td>
      <td><span class="bar"><i style="width:${pct}%"></i></span> ${e.progress.t}/${e.progress.steps}</td>
      <td>${e.tnct}</td><td>${esc(c.map)}</td><td>${esc(c.agents)}</td><td>${esc(c.controller)}</td>
      <td>${esc(c.rch)}</td>
      <td>${canStop ? `<button data-act="stop">stop</button>` : `<button data-act="delete">delete</button>`}</td></tr>`;
  });
  $("#experiments tbody").innerHTML = rows.join("");
}

async function refreshSweeps() {
  let data;
  try { data = await api("GET", "/sweeps?limit=20"); } catch (e) { return; }
  $("#sweeps tbody").innerHTML = data.items.map((s) => {
    const done = (s.counts.completed || 0);
    return `<tr data-sweep="${esc(s.id)}" class="${s.id === state.selectedSweep ? "selected" : ""}">
      <td>${esc(s.id)}</td><td>${esc(s.name || "")}</td><td>${statusTag(s.status)}</td>
      <td>${done}/${s.n_experiments}</td><td><a href="/sweeps/${esc(s.id)}/plot.png" data-open="/sweeps/${esc(s.id)}/plot.png">plot</a></td></tr>`;
  }).join("");
  if (state.selectedSweep) showSweep(state.selectedSweep, false);
}

async function onTableClick(ev) {
  const tr = ev.target.closest("tr[data-id]");
  if (!tr) return;
  const id = tr.dataset.id;
  const act = ev.target.dataset && ev.target.dataset.act;
  try {
    if (act === "stop") { await api("POST", `/experiments/${id}/stop`); }
    else if (act === "delete") { await api("DELETE", `/experiments/${id}`); if (state.selected === id) state.selected = null; }
    else { select(id); }
  } catch (e) { alert(e.message); }
  refreshExperiments();
}

// ---- sweeps ----------------------------------------------------------------------------------
let lastSweepKey = "";
async function showSweep(id, force = true) {
  state.selectedSweep = id;
  let s;
  try { s = await api("GET", `/sweeps/${id}`); } catch (e) { return; }
  $("#sweep-card").hidden = false;
  $("#sweep-id").textContent = `${id} · ${s.status}`;
  const key = JSON.stringify(s.counts);
  if (force || key !== lastSweepKey) {
    setImage($("#sweep-plot"), `/sweeps/${id}/plot.png?ts=${Date.now()}`);
    lastSweepKey = key;
  }
  const axes = s.axes.filter((a) => a !== "seed");
  $("#sweep-cells thead").innerHTML = "<tr>" + axes.map((a) => `<th>${esc(a)}</th>`).join("") +
    "<th>n</th><th>TNCT mean</th><th>95% CI</th></tr>";
  $("#sweep-cells tbody").innerHTML = s.cells.map((c) => "<tr>" + axes.map((a) => `<td>${esc(c.key[a])}</td>`).join("") +
    `<td>${c.n}/${c.n_total}</td><td>${c.tnct_mean == null ? "-" : c.tnct_mean.toFixed(1)}</td>` +
    `<td>${c.ci95 ? c.ci95.map((v) => v.toFixed(1)).join(" – ") : "-"}</td></tr>`).join("");
}

// ---- the live view ---------------------------------------------------------------------------
// Server-sent events read through fetch (EventSource cannot send the Authorization header).
// Returns a handle with close(); reconnects while the run is live, like EventSource.
function openStream(path, handlers) {
  const ctl = { closed: false, abort: null };
  ctl.close = () => { ctl.closed = true; if (ctl.abort) ctl.abort.abort(); };
  async function once() {
    ctl.abort = new AbortController();
    const r = await fetch(path, { headers: authHeaders({ Accept: "text/event-stream" }), signal: ctl.abort.signal });
    if (r.status === 401) { askToken(); throw new Error("unauthorized"); }
    if (!r.ok || !r.body) throw new Error(r.statusText);
    const reader = r.body.getReader();
    const dec = new TextDecoder();
    let buf = "";
    for (;;) {
      const { value, done } = await reader.read();
      if (done) return;
      buf += dec.decode(value, { stream: true });
      let i;
      while ((i = buf.indexOf("\n\n")) >= 0) {
        const block = buf.slice(0, i); buf = buf.slice(i + 2);
        let event = "message"; const data = [];
        for (const line of block.split("\n")) {
          if (line.startsWith("event:")) event = line.slice(6).trim();
          else if (line.startsWith("data:")) data.push(line.slice(5).trim());
        }
        if (data.length && handlers[event]) handlers[event](data.join("\n"));
        if (ctl.closed) return;
      }
    }
  }
  (async () => {
    while (!ctl.closed) {
      try { await once(); } catch (e) { if (ctl.closed) return; }
      if (!ctl.closed) await new Promise((res) => setTimeout(res, 1000));
    }
  })();
  return ctl;
}

// An image or a file behind the token: fetched with the header, shown or opened as a blob URL.
async function fetchBlob(path) {
  const r = await fetch(path, { headers: authHeaders() });
  if (r.status === 401) askToken();
  if (!r.ok) throw new Error(r.statusText);
  return URL.createObjectURL(await r.blob());
}
async function setImage(img, path) {
  try {
    const url = await fetchBlob(path);
    if (img.dataset.blob) URL.revokeObjectURL(img.dataset.blob);
    img.dataset.blob = url; img.src = url;
  } catch (e) { console.warn(e); }
}
async function openAuthorized(path, filename) {
  try {
    const url = await fetchBlob(path);
    const a = document.createElement("a");
    a.href = url;
    if (filename) a.download = filename; else a.target = "_blank";
    document.body.appendChild(a); a.click(); a.remove();
    setTimeout(() => URL.revokeObjectURL(url), 60000);
  } catch (e) { alert(e.message); }
}

function select(id) {
  if (state.source) { state.source.close(); state.source = null; }
  state.selected = id; state.series = []; state.map = null; state.mapCanvas = null;
  $("#live-id").textContent = id;
  $("#result").hidden = true;
  const canvas = $("#grid");
  canvas.dataset.t = "-1";
  document.querySelectorAll("#experiments tbody tr").forEach((tr) => tr.classList.toggle("selected", tr.dataset.id === id));
  const src = openStream(`/experiments/${id}/stream`, {
    init: (data) => {
      const d = JSON.parse(data);
      state.series = [];  // a reconnect starts the series again
      setMap(d.map);
      $("#live-status").textContent = d.status;
    },
    state: (data) => onState(JSON.parse(data)),
    end: (data) => {
      const d = JSON.parse(data);
      src.close();
      if (state.source === src) state.source = null;
      $("#live-status").textContent = d.status;
      showResult(id);
      refreshExperiments();
    },
  });
  state.source = src;
}

function setMap(m) {
  state.map = m;
  const canvas = $("#grid");
  const cell = Math.max(1, Math.floor(Math.min(560 / m.width, 560 / m.height)));
  state.cell = cell;
  canvas.width = m.width * cell; canvas.height = m.height * cell;
  const off = document.createElement("canvas");
  off.width = canvas.width; off.height = canvas.height;
  const g = off.getContext("2d");
  g.fillStyle = "#fafafa"; g.fillRect(0, 0, off.width, off.height);
  g.fillStyle = "#374151";
  m.rows.forEach((row, r) => {
    for (let c = 0; c < row.length; c++) if (row[c] === "@") g.fillRect(c * cell, r * cell, cell, cell);
  });
  state.mapCanvas = off;
  canvas.getContext("2d").drawImage(off, 0, 0);
}

function onState(d) {
  $("#live-status").textContent = d.status;
  $("#live-t").textContent = `${d.progress_t}/${d.steps}`;
  $("#live-tnct").textContent = d.tnct;
  if (d.series && d.series.length) state.series.push(...d.series);
  const f = d.frame;
  if (f) {
    const p = f.packets || {};
    let txt = "none";
    if (p.ul_granted !== undefined) txt = `UL ${p.ul_ok || 0}/${p.ul_granted} · DL ${p.dl_ok || 0}/${p.dl_granted || 0}`;
    else if (p.attempted !== undefined) txt = `${p.delivered || 0}/${p.attempted} delivered, ${p.lost_fbl || 0} FBL, ${p.lost_deadline || 0} late`;
    $("#live-packets").textContent = txt;
    $("#live-connected").textContent = f.connected ? `${f.connected.length}/${f.positions.length}` : "n/a";
    drawFrame(f);
  }
  drawChart();
}

function drawFrame(f) {
  const canvas = $("#grid");
  if (!state.mapCanvas) return;
  const g = canvas.getContext("2d");
  const cell = state.cell;
  g.drawImage(state.mapCanvas, 0, 0);
  const conn = f.connected ? new Set(f.connected) : null;
  g.lineWidth = Math.max(1, cell / 6);
  g.strokeStyle = "#16a34a";
  for (const [r, c] of f.goals) g.strokeRect(c * cell + cell * 0.2, r * cell + cell * 0.2, cell * 0.6, cell * 0.6);
  f.positions.forEach(([r, c], i) => {
    g.fillStyle = conn === null ? "#6b7280" : (conn.has(i) ? "#2563eb" : "#f97316");
    g.beginPath();
    g.arc(c * cell + cell / 2, r * cell + cell / 2, Math.max(1, cell * 0.42), 0, 2 * Math.PI);
    g.fill();
  });
  state.frames += 1;
  canvas.dataset.t = String(f.t);
  canvas.dataset.frames = String(state.frames);
}

function drawChart() {
  const canvas = $("#tnct-chart");
  const g = canvas.getContext("2d");
  const W = canvas.width, H = canvas.height, pad = 28;
  g.clearRect(0, 0, W, H);
  const s = state.series;
  g.fillStyle = "#6b7280"; g.font = "11px sans-serif";
  g.fillText("TNCT", 4, 12);
  if (!s.length) return;
  const tmax = Math.max(1, s[s.length - 1].t + 1), ymax = Math.max(1, s[s.length - 1].tnct);
  g.strokeStyle = "#ddd"; g.beginPath(); g.moveTo(pad, H - pad / 2); g.lineTo(W - 4, H - pad / 2); g.stroke();
  g.strokeStyle = "#2563eb"; g.lineWidth = 1.5; g.beginPath();
  s.forEach((r, i) => {
    const x = pad + (W - pad - 6) * (r.t + 1) / tmax, y = (H - pad / 2) - (H - pad) * r.tnct / ymax;
    if (i === 0) g.moveTo(x, y); else g.lineTo(x, y);
  });
  g.stroke();
  g.fillStyle = "#374151"; g.fillText(String(ymax), 4, 26); g.fillText(`t=${tmax}`, W - 50, H - 2);
}

function showResult(id) {
  $("#result").hidden = false;
  setImage($("#result-plot"), `/experiments/${id}/plot.png?ts=${Date.now()}`);
  // real hrefs (what the link points at); a click fetches them with the token (see init)
  for (const [sel, path] of [["#metrics-link", "metrics"], ["#recording-link", "recording"],
                             ["#animation-link", "animation.gif"]]) {
    $(sel).href = `/experiments/${id}/${path}`; $(sel).dataset.open = `/experiments/${id}/${path}`;
  }
  $("#recording-link").dataset.filename = `${id}.mcap`;
  showTiming(id);
}

// One line: whether a service run's timing was faithful (summary.timing), never a result computed
// under overload shown as if it were not.
async function showTiming(id) {
  const el = $("#result-timing");
  el.textContent = ""; el.className = "timing";
  let tm = null;
  try { tm = ((await api("GET", `/experiments/${id}/metrics`)) || {}).timing; } catch (e) { return; }
  if (!tm || tm.faithful === undefined) return;
  const r = tm.runnable || {};
  const k = tm.dilation == null ? "" : ` at K=${tm.dilation}`;
  el.textContent = tm.faithful
    ? `timing faithful${k} (runnable ${r.mean} on ${tm.cores} cores)`
    : `timing NOT faithful${k}: ${(tm.reasons || []).join("; ")}`;
  el.classList.add(tm.faithful ? "ok" : "overload");
}

// ---- wiring ----------------------------------------------------------------------------------
function init() {
  $("#submit-form").addEventListener("submit", onSubmit);
  $("#experiments").addEventListener("click", onTableClick);
  $("#sweeps").addEventListener("click", (ev) => {
    const tr = ev.target.closest("tr[data-sweep]");
    if (tr && ev.target.tagName !== "A") { showSweep(tr.dataset.sweep); refreshSweeps(); }
  });
  $("#filter-status").addEventListener("change", () => { state.offset = 0; refreshExperiments(); });
  $("#prev-page").addEventListener("click", () => { state.offset = Math.max(0, state.offset - state.limit); refreshExperiments(); });
  $("#next-page").addEventListener("click", () => { state.offset += state.limit; refreshExperiments(); });
  const saveToken = () => {
    sessionStorage.setItem("cdc_token", $("#token").value.trim());
    $("#token").value = ""; $("#token-box").hidden = true;
    loadOptions(); refreshExperiments(); refreshSweeps();
    if (state.selected) select(state.selected);
  };
  $("#token-save").addEventListener("click", saveToken);
  $("#token").addEventListener("keydown", (ev) => { if (ev.key === "Enter") saveToken(); });
  // links to files behind the token (plots, metrics JSON, recordings): fetched with it, then opened
  document.addEventListener("click", (ev) => {
    const a = ev.target.closest("a[data-open]");
    if (!a) return;
    ev.preventDefault();
    openAuthorized(a.dataset.open, a.dataset.filename);
  });
  const h = new URLSearchParams(location.hash.slice(1));
  if (h.get("token")) { sessionStorage.setItem("cdc_token", h.get("token")); history.replaceState(null, "", location.pathname); }
  loadOptions();
  refreshExperiments();
  refreshSweeps();
  setInterval(refreshExperiments, 1500);
  setInterval(refreshSweeps, 3000);
}

document.addEventListener("DOMContentLoaded", init);
