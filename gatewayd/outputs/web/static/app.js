// gatewayd commissioning page: plain JavaScript, no build step, no external resources.
"use strict";

const $ = (id) => document.getElementById(id);
const state = { settings: {}, commands: {}, tumble: null, flagWords: {}, history: [], status: null,
                live: null, ups: [], tumbleDone: [], tumbleActive: false };
const fmt = (x, d = 3) => (x === null || x === undefined || !isFinite(x)) ? "-" : Number(x).toFixed(d);

function el(tag, text, cls) {
  const e = document.createElement(tag);
  if (text !== undefined) e.textContent = text;
  if (cls) e.className = cls;
  return e;
}

function rows(table, pairs) {
  table.replaceChildren(...pairs.map(([k, v, cls]) => {
    const tr = el("tr"); tr.append(el("th", k), el("td", String(v), cls)); return tr;
  }));
}

// --- live view --------------------------------------------------------------------------------------

function drawDial(svg, value) {
  const ns = "http://www.w3.org/2000/svg";
  if (!svg.firstChild) {
    const ring = document.createElementNS(ns, "circle"); ring.setAttribute("r", "50"); ring.setAttribute("class", "ring");
    svg.append(ring);
    for (let a = -90; a <= 90; a += 15) {
      const t = document.createElementNS(ns, "line"), r = (a - 90) * Math.PI / 180;
      t.setAttribute("x1", 44 * Math.cos(r)); t.setAttribute("y1", 44 * Math.sin(r));
      t.setAttribute("x2", 50 * Math.cos(r)); t.setAttribute("y2", 50 * Math.sin(r));
      t.setAttribute("class", a % 45 ? "tick" : "tick major"); svg.append(t);
    }
    const n = document.createElementNS(ns, "line"); n.setAttribute("class", "needle"); svg.append(n);
    const txt = document.createElementNS(ns, "text"); txt.setAttribute("y", "28"); txt.setAttribute("class", "dialtext");
    svg.append(txt);
  }
  const needle = svg.querySelector(".needle"), text = svg.querySelector("text");
  const ok = value !== null && isFinite(value);
  const a = ((ok ? Math.max(-90, Math.min(90, value)) : 0) - 90) * Math.PI / 180;
  needle.setAttribute("x1", 0); needle.setAttribute("y1", 0);
  needle.setAttribute("x2", 46 * Math.cos(a)); needle.setAttribute("y2", 46 * Math.sin(a));
  needle.classList.toggle("invalid", !ok);
  text.textContent = ok ? value.toFixed(2) + "°" : "—";
}

function drawLevel(lon, lat, valid) {
  const mag = Math.max(Math.abs(lon || 0), Math.abs(lat || 0));
  const range = mag < 4 ? 5 : mag < 12 ? 15 : mag < 40 ? 45 : 90;
  $("level-range").textContent = range;
  const b = $("bubble");
  const x = isFinite(lat) ? Math.max(-100, Math.min(100, 100 * lat / range)) : 0;
  const y = isFinite(lon) ? Math.max(-100, Math.min(100, -100 * lon / range)) : 0;
  b.setAttribute("cx", x); b.setAttribute("cy", y);
  b.classList.toggle("invalid", !valid);
}

function drawChart() {
  const c = $("chart"), g = c.getContext("2d"), w = c.width, h = c.height;
  g.clearRect(0, 0, w, h);
  const span = state.settings.history_s || 60, now = Date.now() / 1000;
  const pts = state.history.filter((p) => p[0] >= now - span);
  let lo = -1, hi = 1;
  for (const p of pts) for (const v of [p[1], p[2]]) if (v !== null) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
  const pad = (hi - lo) * 0.1; lo -= pad; hi += pad;
  const X = (t) => (t - (now - span)) / span * (w - 50) + 45, Y = (v) => h - 15 - (v - lo) / (hi - lo) * (h - 25);
  g.strokeStyle = "#ccc"; g.fillStyle = "#666"; g.font = "11px sans-serif"; g.lineWidth = 1;
  for (const v of [lo, (lo + hi) / 2, hi]) {
    g.beginPath(); g.moveTo(45, Y(v)); g.lineTo(w - 5, Y(v)); g.stroke(); g.fillText(v.toFixed(2), 2, Y(v) + 4);
  }
  g.fillText(`-${span}s`, 45, h - 2); g.fillText("now", w - 30, h - 2);
  for (const [idx, color] of [[1, "#1f6feb"], [2, "#d9480f"]]) {
    g.strokeStyle = color; g.lineWidth = 1.5; g.beginPath(); let pen = false;
    for (const p of pts) {
      if (p[idx] === null || !p[4]) { pen = false; continue; }
      if (pen) g.lineTo(X(p[0]), Y(p[idx])); else g.moveTo(X(p[0]), Y(p[idx]));
      pen = true;
    }
    g.stroke();
  }
  // invalid stretches shaded
  g.fillStyle = "rgba(200,0,0,0.12)";
  for (let i = 0; i < pts.length - 1; i++) if (!pts[i][4]) g.fillRect(X(pts[i][0]), 5, X(pts[i + 1][0]) - X(pts[i][0]) + 1, h - 20);
  $("chart-span").textContent = `last ${span} s`;
}

function onLive(doc) {
  state.live = doc;
  const r = doc.result;
  if (!r) { $("valid").textContent = "no data yet"; return; }
  $("slope-long").textContent = fmt(r.slope_long_deg);
  $("slope-lat").textContent = fmt(r.slope_lat_deg);
  $("incl").textContent = fmt(r.inclination_deg);
  $("pitch").textContent = fmt(r.pitch_deg); $("roll").textContent = fmt(r.roll_deg);
  $("err").textContent = fmt(r.error_deg, 4);
  $("temp").textContent = fmt(r.temperature_c, 1);
  $("count").textContent = r.sample_count;
  const valid = $("valid");
  valid.textContent = r.valid ? "valid" : "INVALID";
  valid.className = r.valid ? "ok" : "bad";
  $("flags").replaceChildren(...(r.flag_names || []).map((f) => {
    const li = el("li", `${f}: ${state.flagWords[f] || f}`);
    if ((doc.invalidating || []).includes(f)) li.className = "bad";
    return li;
  }));
  const fault = $("fault");
  const faultText = doc.fault ? `Sensor fault: ${doc.fault}` : (doc.stale ? "Stale: no new sample" : "");
  fault.hidden = !faultText; fault.textContent = faultText;
  const badge = $("state-badge");
  badge.textContent = doc.fault ? "FAULT" : (r.valid ? "valid" : "invalid");
  badge.className = "badge " + (doc.fault ? "bad" : (r.valid ? "ok" : "warn"));
  drawLevel(r.slope_long_deg, r.slope_lat_deg, r.valid);
  drawDial($("dial-long"), r.slope_long_deg); drawDial($("dial-lat"), r.slope_lat_deg);
  state.history.push([doc.wall_s, r.slope_long_deg, r.slope_lat_deg, r.inclination_deg, r.valid]);
  const span = state.settings.history_s || 60;
  while (state.history.length && state.history[0][0] < doc.wall_s - span) state.history.shift();
  drawChart();
  if (r.up) { state.ups.push([doc.wall_s, r.up]); while (state.ups.length && state.ups[0][0] < doc.wall_s - 1.0) state.ups.shift(); }
  renderAlarms(r.profile);
  renderTumbleLive();
}

// --- status ------------------------------------------------------------------------------------------

function onStatus(st) {
  if (!st) return;
  state.status = st;
  $("gw-id").textContent = st.gateway_id; $("sensor-id").textContent = `${st.sensor_id} (${st.chip}) firmware ${st.firmware_version}`;
  const c = st.counters || {};
  rows($("outputs"), Object.entries(st.outputs || {}).map(([n, text]) => {
    const s = text.slice(n.length).trim().split(/[ ,]/)[0];
    const sent = (c.output_published || {})[n], errs = (c.output_errors || {})[n];
    return [n, `${s}, ${sent ?? "-"} sent, ${errs ?? 0} errors${(state.endpoints || {})[n] ? " — " + state.endpoints[n] : ""}`,
            s === "ok" ? "ok" : "bad"];
  }));
  const byKind = Object.entries(c.faults_by_kind || {}).filter(([, n]) => n > 0).map(([k, n]) => `${k} ${n}`).join(", ");
  rows($("faults"), [["now", st.fault || (c.active_data_faults || []).join(", ") || "none", st.fault ? "bad" : "ok"],
                     ["episodes", c.faults ?? st.faults], ["by kind", byKind || "none"],
                     ["recoveries", c.recoveries ?? 0], ["dropped samples", c.dropped_samples ?? 0],
                     ["loop latency", `${fmt((c.loop_latency_ms || {}).last, 2)} ms (max ${fmt((c.loop_latency_ms || {}).max, 2)})`]]);
  $("episodes").replaceChildren(...(st.episodes || []).slice().reverse().map((e) =>
    el("li", `${new Date(e.since * 1000).toLocaleTimeString()} ${e.reason}` +
             (e.until ? ` — cleared after ${(e.until - e.since).toFixed(1)} s` : " — open"))));
  const cal = st.calibration || {};
  rows($("calibration"), [["state", cal.state], ["quality", cal.quality, cal.quality === "POOR" ? "bad" : ""],
                          ["valid", cal.valid ? "yes" : "no (" + (cal.reason || "") + ")"],
                          ["method", cal.method || "none"], ["created", cal.created || "-"],
                          ["residual", fmt(cal.residual_mg) + " mg"], ["message", cal.message || "-"]]);
  const p = cal.progress, last = cal.last_run;
  rows($("cal-progress"), p ? [["collecting", `${fmt(p.elapsed_s, 1)} s, ${p.points} points`],
                               ["quality now", p.quality], ["coverage", fmt(p.coverage, 0) + "°"], ["", p.reason || ""]]
    : last ? [["last run", last.quality], ["points", last.points], ["residual", fmt(last.residual_mg) + " mg"], ["", last.reason || ""]]
      : [["", "not running"]]);
  renderTumbleStatus(cal);
}

function renderAlarms(profile) {
  const pairs = [];
  if (profile) {
    for (const [n, a] of Object.entries(profile.alarms || {}))
      pairs.push([n, `${a.level}${a.latched ? " (latched)" : ""}, value ${fmt(a.value, 2)}`, a.level === "OK" ? "ok" : "bad"]);
    for (const k of ["leveling", "rollover", "solar"]) if (profile[k]) {
      const d = profile[k];
      pairs.push([k, Object.entries(d).filter(([, v]) => typeof v !== "object").slice(0, 4)
        .map(([kk, v]) => `${kk} ${typeof v === "number" ? fmt(v, 2) : v}`).join(", ")]);
    }
  }
  rows($("alarms"), pairs.length ? pairs : [["", "no alarm or profile enabled"]]);
}

// --- tumble guide -----------------------------------------------------------------------------------

function renderTumbleStatus(cal) {
  const t = state.tumble; if (!t) return;
  const tum = cal.tumble || {};
  if (tum.done) state.tumbleDone = tum.done;
  state.tumbleActive = !!tum.active;
  const next = t.positions.find((p) => !state.tumbleDone.includes(p.name));
  $("tumble-steps").replaceChildren(...t.positions.map((p) => el("li", `${p.name}: ${p.description}`,
    state.tumbleDone.includes(p.name) ? "done" : (next && p.name === next.name ? "next" : ""))));
  $("tumble-next").textContent = next ? next.name : "all done";
  $("tumble-desc").textContent = next ? next.description : "";
  $("tumble-progress").max = t.positions.length; $("tumble-progress").value = state.tumbleDone.length;
  $("tumble-count").textContent = `${state.tumbleDone.length}/${t.positions.length}`;
  if (tum.result) $("tumble-result").textContent = `result: quality ${tum.result.quality}, residual ${fmt(tum.result.residual_mg)} mg`;
}

function renderTumbleLive() {
  const t = state.tumble; if (!t || !state.ups.length) return;
  const next = t.positions.find((p) => !state.tumbleDone.includes(p.name));
  const k = t.accel_axes, up = state.ups[state.ups.length - 1][1];
  if (next && up && up.every((v, i) => i >= k || v !== null)) {
    const u = next.up.slice(0, k), r = up.slice(0, k);
    const nr = Math.hypot(...r) || 1, dot = r.reduce((s, v, i) => s + v * u[i], 0) / nr;
    const ang = Math.acos(Math.max(-1, Math.min(1, dot))) * 180 / Math.PI;
    const pose = $("tumble-pose");
    pose.textContent = `${ang.toFixed(1)}° from ${next.name}` + (ang <= 10 ? " — in position" : " — turn it");
    pose.className = ang <= 10 ? "ok" : "warn";
  }
  let sd = 0;
  for (let i = 0; i < k; i++) {
    const xs = state.ups.map((u) => u[1][i]).filter((v) => v !== null);
    if (xs.length < 2) continue;
    const m = xs.reduce((a, b) => a + b, 0) / xs.length;
    sd = Math.max(sd, Math.sqrt(xs.reduce((a, b) => a + (b - m) ** 2, 0) / (xs.length - 1)));
  }
  const still = sd < t.still_std_g;
  $("tumble-still").textContent = `${(sd * 1000).toFixed(2)} mg ${still ? "still" : "moving"}`;
  $("tumble-still").className = still ? "ok" : "warn";
  $("tumble-still-meter").value = Math.max(0, 1 - sd / (3 * t.still_std_g));
}

// --- writes ------------------------------------------------------------------------------------------

function message(text, ok) { const m = $("msg"); m.textContent = text; m.className = "msg " + (ok ? "ok" : "bad"); }

async function post(path, body) {
  const headers = { "Content-Type": "application/json" };
  const token = sessionStorage.getItem("gatewayd-token");
  if (token) headers[state.settings.token_header] = token;
  try {
    const resp = await fetch(path, { method: "POST", headers, body: JSON.stringify(body || {}), credentials: "same-origin" });
    const doc = await resp.json();
    if (!resp.ok || !doc.ok) { message(`refused (${resp.status}): ${doc.error}`, false); return null; }
    message(`${path.split("/").pop()}: done`, true);
    return doc.result;
  } catch (e) { message(`request failed: ${e}`, false); return null; }
}
const command = (name, args) => post(`/api/command/${name}`, args);

function wire() {
  $("token").value = sessionStorage.getItem("gatewayd-token") || "";
  $("token-save").onclick = () => { sessionStorage.setItem("gatewayd-token", $("token").value.trim()); message("token set for this tab", true); };
  $("zero-both").onclick = () => command("zero_set", { axis: "both" });
  $("zero-long").onclick = () => command("zero_set", { axis: "longitudinal" });
  $("zero-lat").onclick = () => command("zero_set", { axis: "lateral" });
  $("preset").onclick = () => command("preset", { axis: $("preset-axis").value, value_deg: parseFloat($("preset-value").value) });
  $("save").onclick = () => post("/api/save", {});
  $("alarm-set").onclick = () => command("alarm_set", { alarm: $("alarm-name").value, warn: parseFloat($("alarm-warn").value),
                                                          trip: parseFloat($("alarm-trip").value), enabled: "on" });
  $("cal-start").onclick = () => command("calibration_start", { method: "runtime" });
  $("cal-stop").onclick = () => command("calibration_stop", {});
  $("tumble-start").onclick = async () => { if (await command("tumble_start", {})) state.tumbleDone = []; };
  $("tumble-step").onclick = async () => {
    const next = state.tumble.positions.find((p) => !state.tumbleDone.includes(p.name));
    if (!next) return;
    const res = await command("tumble_step", { position: next.name });
    if (res) { state.tumbleDone = res.done || [...state.tumbleDone, next.name]; if (res.result) $("tumble-result").textContent =
      `result: quality ${res.result.quality}, residual ${fmt(res.result.residual_mg)} mg`; renderTumbleStatus(state.status?.calibration || {}); }
  };
  $("tumble-cancel").onclick = () => command("tumble_cancel", {});
}

async function init() {
  wire();
  const doc = await (await fetch("/api/state")).json();
  state.settings = doc.settings; state.flagWords = doc.flag_words; state.tumble = doc.tumble;
  state.history = doc.history; state.endpoints = doc.endpoints || {};
  for (const c of doc.commands) state.commands[c.name] = c;
  const alarm = state.commands.alarm_set?.args.find((a) => a.name === "alarm");
  $("alarm-name").replaceChildren(...(alarm?.choices || []).map((n) => el("option", n)));
  const s = doc.settings;
  $("ro-note").textContent = s.writes ? (s.token_available ? "Writes need the token (file under the state directory, logged once at first start)." :
    "Writes are on but no token file could be made: see the log.") : "Read-only: set [outputs.web] writes = true to commission from this page.";
  for (const b of document.querySelectorAll("[data-write]")) b.disabled = !s.writes;
  if (!doc.tumble.available) {
    $("tumble-note").textContent = "This build has no daemon-side tumble commands (tumble_start, tumble_step, tumble_cancel): " +
      "the guide shows the positions, the live pose and stillness; record the steps with `gatewayd calibrate tumble --position NAME` with the daemon stopped.";
    for (const b of document.querySelectorAll("[data-tumble]")) b.disabled = true;
  }
  $("download-list").replaceChildren(...doc.downloads.map((n) => { const li = el("li"); const a = el("a", n); a.href = `/download/${n}`; li.append(a); return li; }));
  onStatus(doc.status); renderTumbleStatus((doc.status || {}).calibration || {});
  if (doc.live) onLive(doc.live);
  const es = new EventSource(`/api/events?hz=${s.rate_hz}`);
  es.addEventListener("live", (e) => onLive(JSON.parse(e.data)));
  es.addEventListener("status", (e) => onStatus(JSON.parse(e.data)));
  es.onerror = () => { const b = $("state-badge"); b.textContent = "disconnected"; b.className = "badge warn"; };
}

document.addEventListener("DOMContentLoaded", init);
