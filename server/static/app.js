// cade dashboard: polls /status (and /readyz, /control) and reloads images only when they change.
"use strict";
const POLL_MS = 400;
const MAP_MS = 1000;
const CONTROL_MS = 2000;
const AXES = ["vertical", "yaw", "longitudinal", "lateral"];
const CHOICES = {
  vertical: ["up", "hold", "down"], yaw: ["rotate left", "hold", "rotate right"],
  longitudinal: ["forward", "hold", "backward"], lateral: ["left", "hold", "right"],
};
const SVG = "http://www.w3.org/2000/svg";
const $ = (id) => document.getElementById(id);
const images = {};  // name -> {key, loading}
let polls = 0, lastMap = 0, lastControl = 0;

function fmt(x, digits = 2) { return x === null || x === undefined ? "–" : Number(x).toFixed(digits); }
function setBadge(el, text, cls) { el.textContent = text; el.className = "badge " + (cls || ""); }
function pose(p) {
  if (!p || p.north === null || p.north === undefined) return "–";
  return `N ${fmt(p.north, 1)} E ${fmt(p.east, 1)} alt ${fmt(p.altitude, 1)} yaw ${fmt(p.yaw_deg, 0)}°`;
}

// Reload <img id="img-NAME"> from /URL when key changed; show the server's reason on 404/503.
function refreshImage(name, url, key) {
  const st = images[name] || (images[name] = { key: null, loading: false });
  if (st.loading || st.key === key) return;
  st.loading = true;
  const img = $("img-" + name), why = $("why-" + name);
  fetch(`${url}?k=${encodeURIComponent(key)}`, { cache: "no-store" }).then(async (r) => {
    if (!r.ok) {
      const body = await r.json().catch(() => ({ detail: r.statusText }));
      why.textContent = `${r.status}: ${body.detail}`;
      img.removeAttribute("src");
      return;
    }
    const blob = await r.blob();
    const old = img.src;
    img.src = URL.createObjectURL(blob);
    if (old.startsWith("blob:")) URL.revokeObjectURL(old);
    why.textContent = "";
    st.key = key;
  }).catch((e) => { why.textContent = String(e); }).finally(() => { st.loading = false; });
}

function el(tag, attrs, parent) {
  const e = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (parent) parent.appendChild(e);
  return e;
}

// Top-down action glyph: forward is up; arrow = longitudinal + lateral, arc = yaw, bar = vertical.
function drawAction(svg, action, colour, width, dashed) {
  const [v, yaw, lon, lat] = action;
  const dx = (lat - 1) * 36, dy = (lon - 1) * 44;
  const dash = dashed ? { "stroke-dasharray": "4 3" } : {};
  if (dx || dy) {
    el("line", { x1: 0, y1: 0, x2: dx, y2: dy, stroke: colour, "stroke-width": width, "marker-end": `url(#tip-${colour.slice(1)})`, ...dash }, svg);
  }
  if (yaw !== 1) {
    const s = yaw === 0 ? -1 : 1;
    el("path", { d: `M 0 -52 A 52 52 0 0 ${s > 0 ? 1 : 0} ${s * 36} -37`, fill: "none", stroke: colour, "stroke-width": width, "marker-end": `url(#tip-${colour.slice(1)})`, ...dash }, svg);
  }
  if (v !== 1) {
    const y = v === 0 ? -30 : 30;
    el("line", { x1: 62, y1: 0, x2: 62, y2: y, stroke: colour, "stroke-width": width, "marker-end": `url(#tip-${colour.slice(1)})`, ...dash }, svg);
  }
}

function renderAction(policy, executed) {
  const svg = $("svg-action");
  svg.replaceChildren();
  const defs = el("defs", {}, svg);
  for (const c of ["#ea580c", "#9ca3af"]) {
    const m = el("marker", { id: `tip-${c.slice(1)}`, viewBox: "0 0 10 10", refX: 5, refY: 5, markerWidth: 4, markerHeight: 4, orient: "auto-start-reverse" }, defs);
    el("path", { d: "M 0 0 L 10 5 L 0 10 z", fill: c }, m);
  }
  el("circle", { cx: 0, cy: 0, r: 5, fill: "#111827" }, svg);
  el("text", { x: -70, y: 70, "font-size": 10, fill: "#6b7280" }, svg).textContent = "top view, forward ↑";
  if (policy) drawAction(svg, policy, "#9ca3af", 3, true);
  if (executed) drawAction(svg, executed, "#ea580c", 4, false);
}

function renderAxes(d) {
  const body = $("axes");
  body.replaceChildren();
  const pol = d.policy ? d.policy.action : null;
  AXES.forEach((axis, i) => {
    const tr = document.createElement("tr");
    const p = pol ? CHOICES[axis][pol[i]] : "–";
    const x = CHOICES[axis][d.action[i]];
    tr.innerHTML = `<td>${axis}</td><td>${p}</td><td class="${pol && pol[i] !== d.action[i] ? "diff" : ""}">${x}</td>`;
    const td = document.createElement("td");
    const bars = document.createElement("div");
    bars.className = "probs";
    const probs = d.policy ? d.policy.probs[i] : [0, 0, 0];
    probs.forEach((q, j) => {
      const s = document.createElement("span");
      s.style.height = `${Math.max(1, q * 22)}px`;
      s.title = `${CHOICES[axis][j]} ${fmt(q, 3)}`;
      if (pol && pol[i] === j) s.className = "chosen";
      bars.appendChild(s);
    });
    td.appendChild(bars);
    tr.appendChild(td);
    body.appendChild(tr);
  });
}

function renderCosts(shield, run) {
  const svg = $("svg-costs");
  svg.replaceChildren();
  if (!shield || !shield.predicted_costs || !shield.predicted_costs.length) return;
  const costs = shield.predicted_costs.map((c) => (c === null ? 0 : c));
  const thr = run && run.shield ? run.shield.threshold : null;
  const checks = run && run.shield ? run.shield.samples : costs.length / 2;
  const W = 360, H = 110, top = Math.max(...costs, thr || 0, 1e-6) * 1.1;
  const bw = W / costs.length;
  costs.forEach((c, i) => {
    const h = (c / top) * H;
    el("rect", { x: i * bw + 1, y: H - h, width: Math.max(1, bw - 2), height: h, fill: i < checks ? "#2563eb" : "#a3a3a3" }, svg).appendChild(
      Object.assign(document.createElementNS(SVG, "title"), { textContent: `row ${i}: ${fmt(c, 4)}` }));
  });
  if (thr !== null) {
    const y = H - (thr / top) * H;
    el("line", { x1: 0, x2: W, y1: y, y2: y, stroke: "#dc2626", "stroke-width": 2 }, svg);
  }
  el("line", { x1: 0, x2: W, y1: H, y2: H, stroke: "#374151" }, svg);
}

// Small line plots of the run: one point per half second of decisions.
function sparkline(svg, ts, ys, colour) {
  svg.replaceChildren();
  const W = +svg.getAttribute("width"), H = +svg.getAttribute("height");
  const pts = ts.map((t, i) => [t, ys[i]]).filter(([, y]) => y !== null && y !== undefined);
  if (pts.length < 2) return;
  const t0 = pts[0][0], t1 = pts[pts.length - 1][0] || t0 + 1;
  let lo = Math.min(...pts.map((p) => p[1])), hi = Math.max(...pts.map((p) => p[1]));
  if (hi - lo < 1e-9) { lo -= 0.5; hi += 0.5; }
  const xy = pts.map(([t, y]) => `${((t - t0) / (t1 - t0 || 1)) * (W - 2) + 1},${H - 2 - ((y - lo) / (hi - lo)) * (H - 4)}`);
  el("polyline", { points: xy.join(" "), fill: "none", stroke: colour, "stroke-width": 1.5 }, svg);
  el("text", { x: 2, y: 10, "font-size": 9, fill: "#6b7280" }, svg).textContent = fmt(hi, 1);
  el("text", { x: 2, y: H - 2, "font-size": 9, fill: "#6b7280" }, svg).textContent = fmt(lo, 1);
}

function renderSeries(series) {
  if (!series) return;
  for (const [name, colour] of [["latency", "#2563eb"], ["overrides", "#dc2626"], ["altitude", "#059669"]]) {
    const ys = series[name === "latency" ? "latency_ms" : name];
    sparkline($("series-" + name), series.t, ys, colour);
    const last = ys.length ? ys[ys.length - 1] : null;
    $(`series-${name}-last`).textContent = name === "overrides" && last !== null ? String(last) : fmt(last, 1);
  }
}

function renderStatus(s) {
  $("mode").textContent = s.mode + (s.finished ? " (finished)" : "");
  $("frames").textContent = s.frames_processed;
  $("override-rate").textContent = `${(100 * s.override_rate).toFixed(1)} %`;
  $("latency").textContent = `${fmt(s.latency_ms.p50)} / ${fmt(s.latency_ms.p99)}`;
  $("uptime").textContent = `${Math.round(s.uptime_s)} s`;
  const faults = Object.entries(s.faults || {});
  $("faults").textContent = faults.length ? faults.map(([k, v]) => `${k} ×${v}`).join(", ") : "none";
  const live = s.source && s.source.watchdog;
  if (live) {
    const v = s.source.vehicle || {};
    setBadge($("watchdog-state"), live.state, live.state);
    $("phase").textContent = s.source.phase || "–";
    $("px4-mode").textContent = v.flight_mode || "–";
    $("vehicle-link").textContent = `${v.connected ? "link up" : "link down"} · ` +
      `${v.armed ? "armed" : "disarmed"} · ${v.in_air ? "in air" : "on the ground"}`;
    $("vehicle").textContent = pose(v.pose);
    $("watchdog-faults").textContent = live.faults.length ? live.faults.join(", ") : "none";
    $("setpoint").textContent = pose(s.source.setpoint);
    $("transitions").replaceChildren(...live.transitions.slice(-6).reverse().map((t) => {
      const li = document.createElement("li");
      li.textContent = `t=${fmt(t.t, 1)} ${t.from} → ${t.to} (${t.who}) ${t.faults.join(", ")}`;
      return li;
    }));
  } else {
    setBadge($("watchdog-state"), "open loop (no vehicle)", "");
    for (const id of ["phase", "px4-mode", "vehicle-link", "vehicle"]) $(id).textContent = "–";
    $("watchdog-faults").textContent = "–";
    $("setpoint").textContent = s.last_decision ? pose(s.last_decision.waypoint) + " (dead-reckoned)" : "–";
  }
  renderSeries(s.series);
  $("map-kind").textContent = s.world ? `(river ${s.world})` : "(waypoint track)";
  const d = s.last_decision;
  if (d && d.action) {
    $("frame-id").textContent = `frame ${d.frame}`;
    renderAction(d.policy ? d.policy.action : null, d.action);
    renderAxes(d);
    const sh = d.shield;
    if (sh) {
      setBadge($("verdict"), sh.overridden ? "overridden" : sh.reason, sh.reason);
      $("min-cost").textContent = fmt(sh.min_check_cost, 3);
      $("steps").textContent = sh.steps_completed;
    } else {
      setBadge($("verdict"), d.faults && d.faults.length ? "fault: " + d.faults[0] : "shield off", d.faults && d.faults.length ? "bad" : "");
    }
    $("threshold").textContent = s.run && s.run.shield ? fmt(s.run.shield.threshold, 2) : "–";
    renderCosts(sh, s.run);
  }
  refreshImage("frame", "/frame.jpg", s.view_seq);
  refreshImage("mask", "/mask.png", s.view_seq);
  refreshImage("patches", "/patches.png", s.frames_processed);
  const now = Date.now();
  if (now - lastMap >= MAP_MS) { lastMap = now; refreshImage("map", "/map.png", s.frames_processed); }
}

async function refreshControl() {
  const r = await fetch("/control", { cache: "no-store" });
  const c = await r.json();
  const last = c.requests.length ? c.requests[c.requests.length - 1] : null;
  $("control-info").textContent = (c.enabled ? "enabled" : "disabled (no token configured)") +
    (c.accepting ? " · vehicle under control" : " · no vehicle under control") +
    (last ? ` · last: #${last.id} ${last.command} (${last.status})` : "");
}

async function poll() {
  try {
    const [sr, rr] = await Promise.all([fetch("/status", { cache: "no-store" }), fetch("/readyz", { cache: "no-store" })]);
    const s = await sr.json(), ready = await rr.json();
    setBadge($("ready"), ready.ready ? "ready" : "not ready", ready.ready ? "ok" : "warn");
    renderStatus(s);
    const now = Date.now();
    if (now - lastControl >= CONTROL_MS) { lastControl = now; await refreshControl(); }
    setBadge($("link"), "live", "ok");
    polls += 1;
    document.body.dataset.polls = String(polls);
  } catch (e) {
    setBadge($("link"), "no connection", "bad");
  }
  setTimeout(poll, POLL_MS);
}

for (const b of document.querySelectorAll("button[data-command]")) {
  b.addEventListener("click", async () => {
    const token = $("token").value.trim();
    const r = await fetch(`/control/${b.dataset.command}`, {
      method: "POST", headers: token ? { Authorization: `Bearer ${token}` } : {},
    });
    const body = await r.json().catch(() => ({}));
    $("control-result").textContent = r.ok ? `#${body.id} ${body.command}: ${body.status}` : `${r.status}: ${body.detail}`;
    lastControl = 0;
  });
}
poll();
