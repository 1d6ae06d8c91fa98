// The jaxrov twin page: one WebSocket, one canvas (NED: north up, east right, metres).
// No external script, font or image: it must work on a vehicle's offline network.
"use strict";
(function () {
  const $ = (id) => document.getElementById(id);
  const DASH = "\u2014";
  const twin = (window.twin = {
    messages: 0, lastState: null, static: null, trail: [], fixes: [], marker: null,
    rate: 0, epoch: null, connected: false, sonarDrawn: { cells: 0, returns: 0 },
  });
  let arrivals = [];
  let sliderBusy = false;
  let speedSet = false;

  const num = (v) => typeof v === "number" && isFinite(v);
  function fmt(v, digits, unit) {
    if (!num(v)) return DASH;
    return v.toFixed(digits) + (unit ? " " + unit : "");
  }
  const deg = (r) => (num(r) ? (r * 180) / Math.PI : null);
  function setText(id, text, cls) {
    const el = $(id);
    if (el.textContent !== text) el.textContent = text;
    if (cls !== undefined) el.className = cls;
  }

  // ---- geometry --------------------------------------------------------------------
  const canvas = $("map");
  const ctx = canvas.getContext("2d");
  let view = null;
  function fitView(st) {
    const ws = st && st.workspace_ned;
    if (!ws || !ws.length) return null;
    let nmin = Infinity, nmax = -Infinity, emin = Infinity, emax = -Infinity;
    for (const [n, e] of ws) {
      nmin = Math.min(nmin, n); nmax = Math.max(nmax, n);
      emin = Math.min(emin, e); emax = Math.max(emax, e);
    }
    const pad = 2.0, px = 24;
    nmin -= pad; nmax += pad; emin -= pad; emax += pad;
    const s = Math.min((canvas.width - 2 * px) / (emax - emin), (canvas.height - 2 * px) / (nmax - nmin));
    const ox = (canvas.width - s * (emax - emin)) / 2, oy = (canvas.height - s * (nmax - nmin)) / 2;
    return { s, X: (e) => ox + (e - emin) * s, Y: (n) => oy + (nmax - n) * s, nmin, nmax, emin, emax };
  }
  const P = (p) => [view.X(p[1]), view.Y(p[0])];
  const unit = (h) => [Math.cos(h), Math.sin(h)]; // NED: (north, east)

  function polyline(pts, style, width, dash) {
    if (!pts || pts.length < 2) return;
    ctx.beginPath();
    pts.forEach((p, i) => { const [x, y] = P(p); if (i) ctx.lineTo(x, y); else ctx.moveTo(x, y); });
    ctx.strokeStyle = style; ctx.lineWidth = width; ctx.setLineDash(dash || []);
    ctx.stroke(); ctx.setLineDash([]);
  }
  function dot(p, r, fill, stroke) {
    const [x, y] = P(p);
    ctx.beginPath(); ctx.arc(x, y, r, 0, 2 * Math.PI);
    if (fill) { ctx.fillStyle = fill; ctx.fill(); }
    if (stroke) { ctx.strokeStyle = stroke; ctx.lineWidth = 1; ctx.stroke(); }
  }

  function draw() {
    const st = twin.static, S = twin.lastState;
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    ctx.fillStyle = "#fff"; ctx.fillRect(0, 0, canvas.width, canvas.height);
    if (!view) return;
    // metre grid
    ctx.strokeStyle = "#eef"; ctx.lineWidth = 1;
    for (let e = Math.ceil(view.emin); e <= view.emax; e += 1) {
      ctx.beginPath(); ctx.moveTo(view.X(e), view.Y(view.nmin)); ctx.lineTo(view.X(e), view.Y(view.nmax)); ctx.stroke();
    }
    for (let n = Math.ceil(view.nmin); n <= view.nmax; n += 1) {
      ctx.beginPath(); ctx.moveTo(view.X(view.emin), view.Y(n)); ctx.lineTo(view.X(view.emax), view.Y(n)); ctx.stroke();
    }
    ctx.fillStyle = "#889"; ctx.font = "10px sans-serif";
    for (let e = Math.ceil(view.emin / 5) * 5; e <= view.emax; e += 5) ctx.fillText(e + " E", view.X(e) + 2, view.Y(view.nmin) - 3);
    for (let n = Math.ceil(view.nmin / 5) * 5; n <= view.nmax; n += 5) ctx.fillText(n + " N", view.X(view.emin) + 2, view.Y(n) - 2);
    // workspace, entry, gate, goal
    const ws = st.workspace_ned;
    polyline(ws.concat([ws[0]]), "#222", 2);
    if (st.entry_ned) polyline(st.entry_ned, "#888", 4);
    if (st.gate_ned) polyline(st.gate_ned, "rgba(44,160,44,0.75)", 7);
    if (st.goal_ned) dot(st.goal_ned, 4, "#2ca02c");
    // obstacles: true radius filled, inflated by the safety radius dashed
    const obs = st.obstacles_ned || [], rad = st.obstacle_radii_m || [];
    obs.forEach((c, i) => {
      const [x, y] = P(c), r = rad[i] || 0;
      ctx.beginPath(); ctx.arc(x, y, r * view.s, 0, 2 * Math.PI); ctx.fillStyle = "rgba(127,127,127,0.55)"; ctx.fill();
      if (num(st.safety_radius_m)) {
        ctx.beginPath(); ctx.arc(x, y, (r + st.safety_radius_m) * view.s, 0, 2 * Math.PI);
        ctx.setLineDash([4, 3]); ctx.strokeStyle = "#777"; ctx.lineWidth = 1; ctx.stroke(); ctx.setLineDash([]);
      }
    });
    if (!S) return;
    // the sonar (issue 34): the built map's blocked cells (orange squares, the cells the
    // grid reads) and the last period's first returns (yellow dots)
    const so = S.sonar || {}, cells = so.map_obstacles_ned || [], rets = so.returns_ned || [];
    let drawnCells = 0, drawnReturns = 0;
    cells.forEach((c, i) => {
      const r = (so.map_obstacle_radii_m || [])[i];
      if (!num(r) || !Array.isArray(c)) return;
      const [x, y] = P(c), h = r * Math.SQRT1_2 * view.s;
      ctx.fillStyle = "rgba(230,120,0,0.45)"; ctx.fillRect(x - h, y - h, 2 * h, 2 * h);
      drawnCells++;
    });
    rets.forEach((p) => { if (Array.isArray(p)) { dot(p, 1.8, "#ffd600", "#8a6d00"); drawnReturns++; } });
    twin.sonarDrawn = { cells: drawnCells, returns: drawnReturns };
    // the shadow run (the twin from the start of the crossing)
    if (S.shadow && S.shadow.path_ned) polyline(S.shadow.path_ned, "rgba(255,127,14,0.8)", 1.5, [5, 4]);
    // what the policy saw at the last decision: grid cells and boundary rays
    const d = S.decision;
    if (d && d.pos_ned && num(d.heading_rad)) {
      if (d.rays && st.ray_angles_rad) {
        st.ray_angles_rad.forEach((a, i) => {
          const rho = d.rays[i]; if (!num(rho)) return;
          const L = rho * st.ray_max_m, u = unit(d.heading_rad + a);
          const end = [d.pos_ned[0] + L * u[0], d.pos_ned[1] + L * u[1]];
          polyline([d.pos_ned, end], "rgba(23,190,207,0.9)", 1);
          if (L < st.ray_max_m - 1e-6) dot(end, 2.5, "#17becf", "#000");
        });
      }
      if (d.grid && st.grid_distances_m) {
        const sc = st.grid_speed_scales || [1];
        sc.forEach((s, si) => st.grid_distances_m.forEach((dist, j) => st.grid_directions_rad.forEach((a, k) => {
          const u = unit(d.heading_rad + a), R = s * dist;
          const c = [d.pos_ned[0] + R * u[0], d.pos_ned[1] + R * u[1]];
          const occ = d.grid[si] && d.grid[si][j] && d.grid[si][j][k];
          const [x, y] = P(c);
          if (occ) { ctx.fillStyle = "#d62728"; ctx.fillRect(x - 3, y - 3, 6, 6); ctx.strokeStyle = "#000"; ctx.lineWidth = 0.5; ctx.strokeRect(x - 3, y - 3, 6, 6); }
          else { ctx.beginPath(); ctx.arc(x, y, 1.8, 0, 2 * Math.PI); ctx.strokeStyle = "rgba(148,103,189,0.7)"; ctx.lineWidth = 0.7; ctx.stroke(); }
        })));
      }
    }
    // raw fixes, trail, twin prediction
    for (const f of twin.fixes) {
      if (f[2]) dot(f, 1.3, "rgba(120,120,120,0.6)");
      else { const [x, y] = P(f); ctx.strokeStyle = "#d62728"; ctx.lineWidth = 1.5; ctx.beginPath(); ctx.moveTo(x - 3, y - 3); ctx.lineTo(x + 3, y + 3); ctx.moveTo(x + 3, y - 3); ctx.lineTo(x - 3, y + 3); ctx.stroke(); }
    }
    polyline(twin.trail, "#1f77b4", 2);
    const tw = S.twin;
    if (tw && tw.path_ned) {
      polyline(tw.path_ned, tw.alarm ? "#d32f2f" : "#e377c2", 2.2);
      tw.path_ned.forEach((p, i) => { if (i) dot(p, 2, tw.alarm ? "#d32f2f" : "#e377c2"); });
    }
    // the chosen heading (the decision's target), over the paths
    if (d && d.pos_ned && num(d.target_heading_rad)) {
      const u = unit(d.target_heading_rad);
      polyline([d.pos_ned, [d.pos_ned[0] + 1.6 * u[0], d.pos_ned[1] + 1.6 * u[1]]], "#2ca02c", 3.5);
    }
    // the vehicle
    if (S.pose && S.pose.pos_ned) {
      const p = S.pose.pos_ned, h = num(S.pose.heading_rad) ? S.pose.heading_rad : 0;
      const [x, y] = P(p), L = 0.6 * view.s, W = 0.35 * view.s;
      const fx = Math.sin(h), fy = -Math.cos(h); // heading on screen (east right, north up)
      ctx.beginPath();
      ctx.moveTo(x + fx * L, y + fy * L);
      ctx.lineTo(x - fx * L * 0.6 - fy * W, y - fy * L * 0.6 + fx * W);
      ctx.lineTo(x - fx * L * 0.6 + fy * W, y - fy * L * 0.6 - fx * W);
      ctx.closePath(); ctx.fillStyle = "#0d47a1"; ctx.fill(); ctx.strokeStyle = "#fff"; ctx.lineWidth = 1; ctx.stroke();
      twin.marker = { n: p[0], e: p[1], heading_rad: h, x, y };
    }
  }

  function drawProbs(S) {
    const c = $("probs"), g = c.getContext("2d");
    g.clearRect(0, 0, c.width, c.height);
    const d = S && S.decision, st = twin.static || {};
    if (!d || !Array.isArray(d.probs)) return;
    const n = d.probs.length, bw = c.width / n, H = c.height - 16;
    const mask = Array.isArray(d.shield_mask) ? d.shield_mask : null;
    d.probs.forEach((p, i) => {
      const h = num(p) ? p * H : 0;
      const masked = mask && !mask[i];
      g.fillStyle = masked ? "#ccc" : i === d.action ? "#2ca02c" : "#7da7d9";
      g.fillRect(i * bw + 3, H - h, bw - 6, h);
      if (masked) { g.strokeStyle = "#b71c1c"; g.beginPath(); g.moveTo(i * bw + 3, 2); g.lineTo((i + 1) * bw - 3, H); g.stroke(); }
      g.fillStyle = "#445"; g.font = "10px sans-serif";
      const a = st.action_angles_rad ? Math.round(deg(st.action_angles_rad[i])) : i;
      g.fillText(String(a), i * bw + 4, c.height - 3);
    });
  }

  function ageText(v, limit) {
    if (!num(v)) return [DASH, ""];
    return [v.toFixed(2) + " s", limit && v > limit ? "stale" : ""];
  }

  function panel(S) {
    const st = twin.static || {};
    const server = S.server || {};
    setText("mission", st.name || DASH);
    setText("mode", server.mode || DASH);
    setText("t", fmt(S.t, 2, "s"));
    const pose = S.pose;
    setText("pos", pose && pose.pos_ned ? pose.pos_ned[0].toFixed(2) + ", " + pose.pos_ned[1].toFixed(2) + " m" : DASH);
    setText("heading", pose ? fmt(deg(pose.heading_rad), 1, "deg") : DASH);
    setText("depth", pose ? fmt(pose.depth_m, 2, "m") : DASH);
    setText("decisions", String(S.decisions ?? DASH));
    const c = S.command;
    setText("command", c ? `${c.mode ?? DASH} vn ${fmt(c.vn, 2)} ve ${fmt(c.ve, 2)}${c.sent === false ? " (not sent)" : ""}` : DASH);
    const sf = S.safety || {};
    setText("safety-state", sf.state || DASH, sf.state ? "state-" + sf.state : "");
    setText("safety-reason", sf.reason || DASH);
    setText("last-event", sf.last_event || DASH);
    const e = S.end;
    setText("exit", e ? `${e.exit_name ?? DASH} (${e.exit_code ?? DASH}): ${e.reason ?? DASH}` : DASH);
    const L = S.link || {};
    const [ta, tc] = ageText(L.telemetry_age_s, 1.0);
    setText("tel-age", ta + (L.telemetry_age_source === "log" ? " (since last fix)" : ""), tc);
    const [ha, hc] = ageText(L.heartbeat_age_s, 3.0);
    setText("hb-age", ha, hc);
    setText("rejected", num(L.rejected_frames) ? String(L.rejected_frames) + (num(L.signature_rejects) && L.signature_rejects ? ` (${L.signature_rejects} signature)` : "") : DASH);
    setText("rejected-fixes", num(L.rejected_fixes) ? String(L.rejected_fixes) : DASH);
    setText("foreign", num(L.foreign_frames) ? String(L.foreign_frames) : DASH);
    const lr = L.last_reject;
    setText("last-reject", lr ? `${fmt(lr.t, 1, "s")}: ${lr.reason || "rejected"}` : DASH);
    if (server.mode === "live") {
      const [wa, wc] = ageText(server.wall_age_s, 2.0);
      setText("wall-age", wa === DASH ? DASH : wa + " ago", wc);
    } else setText("wall-age", server.mode === "replay" ? "replay" : DASH, "");
    setText("rate", twin.rate.toFixed(1) + " /s");
    const d = S.decision;
    const mask = d && Array.isArray(d.shield_mask) ? ` shield allows ${d.shield_mask.filter(Boolean).length}/${d.shield_mask.length}` : "";
    const filt = d && d.filtered && d.filtered !== "kept" ? ` [filter: ${d.filtered}${num(d.policy_action) ? ", policy a" + d.policy_action : ""}]` : "";
    if (d && num(d.action)) {
      setText("action", `#${d.index ?? DASH}: a${d.action} (${fmt(deg(d.delta_theta_rad), 0, "deg")}) -> ${fmt(deg(d.target_heading_rad), 0, "deg")}${mask}${filt}`);
    } else if (d && d.index !== undefined && d.index !== null) {
      setText("action", `#${d.index}: no action (hold)${mask}${filt}`);
    } else setText("action", DASH);
    setText("compute", d ? fmt(d.compute_us, 0, "us") : DASH);
    const tw = S.twin || {};
    setText("divergence", fmt(tw.divergence_m, 2, "m") + (num(tw.divergence_max_m) ? ` (max ${tw.divergence_max_m.toFixed(2)})` : ""), tw.alarm ? "stale" : "");
    setText("threshold", fmt(tw.threshold_m, 2, "m"));
    setText("alarms", num(tw.alarm_count) ? String(tw.alarm_count) + (num(tw.alarm_last_t) ? ` (last at ${tw.alarm_last_t.toFixed(1)} s)` : "") : DASH);
    setText("prediction", tw.path_ned ? `${tw.path_ned.length - 1} steps, ${tw.outcome}` : (tw.error || (tw.has_policy ? DASH : "no policy: shadow run only")));
    setText("agrees", tw.agrees === true ? "yes" : tw.agrees === false ? "NO" : DASH);
    $("alarm").hidden = !tw.alarm;
    $("stopbox").hidden = !server.stop_enabled;
    // replay controls
    const r = server.replay;
    $("replay").hidden = !r;
    if (r) {
      const sl = $("slider");
      sl.min = r.t0; sl.max = r.t1;
      if (!sliderBusy) sl.value = r.t;
      setText("replay-time", `${fmt(r.t, 1)} / ${fmt(r.t1, 1)} s, x${r.speed}`);
      setText("play", r.playing ? "pause" : "play");
      if (!speedSet) { $("speed").value = String(r.speed); speedSet = true; }
    }
  }

  // ---- transport ---------------------------------------------------------------------
  let ws = null;
  function send(obj) { if (ws && ws.readyState === 1) ws.send(JSON.stringify(obj)); }
  $("play").addEventListener("click", () => send({ cmd: $("play").textContent === "pause" ? "pause" : "play" }));
  $("speed").addEventListener("change", () => send({ cmd: "speed", speed: parseFloat($("speed").value) }));
  const slider = $("slider");
  slider.addEventListener("input", () => { sliderBusy = true; send({ cmd: "seek", t: parseFloat(slider.value) }); });
  slider.addEventListener("change", () => { send({ cmd: "seek", t: parseFloat(slider.value) }); setTimeout(() => (sliderBusy = false), 300); });

  // STOP (only when the server offers it): two clicks within 4 s, then the loop's safety
  // path (as Ctrl-C). The token, needed beyond localhost, comes from the page's URL.
  let stopArmed = null;
  const token = new URLSearchParams(location.search).get("token") || "";
  $("stop").addEventListener("click", async () => {
    const b = $("stop");
    if (!stopArmed) {
      b.textContent = "confirm STOP"; b.classList.add("armed");
      stopArmed = setTimeout(() => { stopArmed = null; b.textContent = "STOP"; b.classList.remove("armed"); }, 4000);
      return;
    }
    clearTimeout(stopArmed); stopArmed = null; b.textContent = "STOP"; b.classList.remove("armed");
    try {
      const r = await fetch("/api/stop", { method: "POST", headers: { "X-Twin-Stop": "1", "X-Twin-Token": token } });
      const j = await r.json();
      setText("stop-status", r.ok ? "stop requested" : "refused: " + (j.error || r.status));
    } catch (e) { setText("stop-status", "stop failed: " + e); }
  });

  function onMessage(ev) {
    const m = JSON.parse(ev.data);
    if (m.type === "full") {
      twin.static = m.static || {};
      view = fitView(twin.static);
      twin.trail = m.trail || [];
      twin.fixes = m.fixes || [];
    } else {
      for (const p of m.trail || []) twin.trail.push(p);
      for (const f of m.fixes || []) twin.fixes.push(f);
    }
    twin.epoch = m.epoch;
    twin.lastState = m.state;
    twin.messages += 1;
    const now = performance.now();
    arrivals.push(now);
    while (arrivals.length && now - arrivals[0] > 2000) arrivals.shift();
    twin.rate = arrivals.length / 2;
    panel(m.state);
    drawProbs(m.state);
    draw();
    window.dispatchEvent(new CustomEvent("twin:update")); // the 3D view (twin3d.js) follows
  }
  function connect() {
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    ws = new WebSocket(`${proto}//${location.host}/ws`);
    ws.onopen = () => { twin.connected = true; setText("conn", "connected", "pill ok"); };
    ws.onmessage = onMessage;
    ws.onclose = () => {
      twin.connected = false;
      setText("conn", "disconnected (last state shown)", "pill bad");
      setTimeout(connect, 1000);
    };
  }
  draw();
  connect();
})();
