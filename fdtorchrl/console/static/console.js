// The fdtorchrl operator console: frames and state in, device events out (no build step, no library).
"use strict";
(function () {
  const token = new URLSearchParams(location.search).get("token") || "";
  const $ = (id) => document.getElementById(id);
  // What tests and benchmarks read: every state message's summary, frame arrivals, key-to-step latencies.
  const record = (window.fdConsole = { hello: null, state: null, steps: [], frames: 0, frameTimes: [], frameSizes: [], policyViews: 0, policyCameras: {}, phases: [], latencies: [], refused: [], sent: 0 });
  let ws = null, seq = 0, held = new Set(), pending = new Map(), frameUrl = null;
  let padTakeover = false, padLast = 0, padWasActive = false;

  function send(msg) {
    if (!ws || ws.readyState !== WebSocket.OPEN) return;
    msg.token = token;
    ws.send(JSON.stringify(msg));
    record.sent++;
  }
  function command() {
    const hello = record.hello;
    const cmd = hello.defaults.slice();
    for (const k of held) { const m = hello.keymap[k]; if (m) cmd[m[0]] = m[1]; }
    return cmd;
  }
  function device(fields) {
    const s = seq++;
    pending.set(s, performance.now());
    send(Object.assign({ type: "device", seq: s }, fields));
    $("command").textContent = fields.action ? fields.action.map((v) => v.toFixed(2)).join(" ") : "-";
  }
  function inControl() { return !!(record.state && record.state.in_control); }
  function setControl(want) { device({ action: command(), takeover: want }); }
  function setPause(p) { send({ type: "pause", value: p }); }

  function connect() {
    const proto = location.protocol === "https:" ? "wss" : "ws";
    ws = new WebSocket(`${proto}://${location.host}/ws?token=${encodeURIComponent(token)}`);
    ws.binaryType = "blob";
    ws.onmessage = (ev) => (typeof ev.data === "string" ? onJson(JSON.parse(ev.data)) : onFrame(ev.data));
    ws.onclose = () => { $("phase").textContent = "disconnected"; };
  }
  function onFrame(blob) {
    record.frames++;
    record.frameTimes.push(performance.now());
    record.frameSizes.push(blob.size);
    if (frameUrl) URL.revokeObjectURL(frameUrl);
    frameUrl = URL.createObjectURL(blob);
    $("frame").src = frameUrl;
  }
  // The policy's camera images, each at its own size scaled up by a whole factor (pixelated: the pixels it reads).
  function onPolicyView(msg) {
    const box = $("policy-cams");
    record.policyViews++;
    for (const cam of msg.cameras) {
      let fig = Array.from(box.children).find((f) => f.dataset.camera === cam.name);
      if (!fig) {
        fig = document.createElement("figure");
        fig.dataset.camera = cam.name;
        fig.appendChild(document.createElement("img")).alt = `camera ${cam.name} as the policy sees it`;
        fig.appendChild(document.createElement("figcaption"));
        box.appendChild(fig);
      }
      const img = fig.firstChild, scale = Math.max(1, Math.floor(256 / Math.max(cam.width, cam.height)));
      img.width = cam.width * scale; img.height = cam.height * scale;
      img.src = "data:image/png;base64," + cam.png;
      fig.lastChild.textContent = `${cam.name} (${cam.width}x${cam.height})`;
      record.policyCameras[cam.name] = { width: cam.width, height: cam.height, step: msg.step };
    }
    $("policy-step").textContent = msg.step;
    $("policy").className = "panel shown";
  }
  function onJson(msg) {
    if (msg.type === "hello") {
      record.hello = msg;
      $("title").textContent = `${msg.algorithm} on ${msg.task}, ${msg.control_hz} Hz, deadman ${msg.deadman_s} s (${msg.on_deadman})`;
      const keys = Object.entries(msg.keymap).map(([k, [d, v]]) => `${k}: dim ${d} ${v > 0 ? "+" : ""}${v}`);
      $("keys").textContent = `keys: t take over / hand back, p pause; ${keys.join(", ")}; gamepad: sticks = dims 0-2, A = dim 3, Y = take over`;
      onJson(msg.state);
      if (msg.policy_view) onPolicyView(msg.policy_view);
    } else if (msg.type === "policy_view") {
      onPolicyView(msg);
    } else if (msg.type === "state") {
      onState(msg);
    } else if (msg.type === "refused") {
      record.refused.push(msg);
      $("refused").textContent = msg.refused;
    }
  }
  function onState(st) {
    record.state = st;
    if (record.phases[record.phases.length - 1] !== st.phase) record.phases.push(st.phase);
    const now = performance.now();
    for (const [s, t0] of pending) if (s <= st.ack) { record.latencies.push(now - t0); pending.delete(s); }
    if (st.phase === "acting" && st.action) record.steps.push({ episode: st.episode, step: st.step, intervened: st.intervened, action: st.action, in_control: st.in_control, period_ms: st.period_ms, rendered: st.counters.frames, render_ms: st.counters.render_ms, t: now });
    $("phase").textContent = st.phase === "training" ? "training (between episodes)" : st.phase;
    $("phase").className = st.phase.split(" ")[0];
    $("episode").textContent = `${st.episode} of ${st.episodes}`;
    $("step").textContent = st.step === undefined ? "-" : st.step;
    $("interventions").textContent = `${st.intervened_episodes} episodes, ${st.intervened_steps} steps (${st.episode_intervened_steps} this episode)`;
    $("events").textContent = `${st.counters.events} / ${st.counters.dropped}`;
    $("deadman").textContent = st.counters.deadman;
    $("refused").textContent = st.counters.refused;
    $("pause").textContent = st.phase === "paused" ? "resume (p)" : "pause (p)";
    const c = $("control");
    c.textContent = st.in_control ? "YOU are in control" : "policy in control";
    c.className = st.in_control ? "operator" : "policy";
    drawChunk(st.chunk, st.chunk_offset, st.action);
    drawSR(st.evals, st.episodes);
  }
  function drawChunk(chunk, offset, action) {
    const cv = $("chunk"), g = cv.getContext("2d");
    g.clearRect(0, 0, cv.width, cv.height);
    if (!chunk) return;
    const rows = chunk.length, dims = chunk[0].length, h = cv.height / rows, w = cv.width / dims;
    for (let r = 0; r < rows; r++) for (let d = 0; d < dims; d++) {
      const v = Math.max(-1, Math.min(1, chunk[r][d])), x0 = d * w + w / 2, bw = (v * (w - 8)) / 2;
      g.fillStyle = v >= 0 ? "#4a9" : "#c64";
      g.fillRect(Math.min(x0, x0 + bw), r * h + 3, Math.abs(bw), h - 6);
      g.fillStyle = "#555"; g.fillRect(x0, r * h, 1, h);
    }
    g.strokeStyle = "#fff"; g.strokeRect(1, offset * h + 1, cv.width - 2, h - 2);
  }
  function drawSR(evals, episodes) {
    const cv = $("sr"), g = cv.getContext("2d");
    g.clearRect(0, 0, cv.width, cv.height);
    g.strokeStyle = "#444"; g.strokeRect(0, 0, cv.width, cv.height);
    if (!evals || !evals.length) return;
    const xmax = Math.max(episodes, 1), px = (e) => 6 + (e / xmax) * (cv.width - 12), py = (sr) => cv.height - 6 - sr * (cv.height - 12);
    g.strokeStyle = "#6c6"; g.fillStyle = "#6c6"; g.beginPath();
    evals.forEach(([e, sr], i) => (i ? g.lineTo(px(e), py(sr)) : g.moveTo(px(e), py(sr))));
    g.stroke();
    for (const [e, sr] of evals) { g.beginPath(); g.arc(px(e), py(sr), 3, 0, 7); g.fill(); }
    g.fillText(`SR ${evals[evals.length - 1][1].toFixed(2)} at episode ${evals[evals.length - 1][0]}`, 8, 14);
  }

  function onKey(ev, down) {
    if (!record.hello || ev.ctrlKey || ev.metaKey || ev.altKey) return;
    const k = ev.key.toLowerCase();
    if (down && k === "t") { if (!ev.repeat) setControl(!inControl()); ev.preventDefault(); return; }
    if (down && k === "p") { if (!ev.repeat) setPause(!(record.state && record.state.phase === "paused")); ev.preventDefault(); return; }
    if (!(k in record.hello.keymap)) return;
    (down ? held.add(k) : held.delete(k));
    device({ action: command() }); // every press, repeat and release is input: it keeps the deadman alive
    ev.preventDefault();
  }
  window.addEventListener("keydown", (ev) => onKey(ev, true));
  window.addEventListener("keyup", (ev) => onKey(ev, false));
  window.addEventListener("blur", () => { if (held.size) { held.clear(); device({ action: command() }); } });
  $("takeover").onclick = () => setControl(true);
  $("handback").onclick = () => setControl(false);
  $("pause").onclick = () => setPause(!(record.state && record.state.phase === "paused"));

  // The Gamepad API, where a gamepad is present: polled each animation frame, sent at most every 50 ms.
  function pollPad() {
    const pads = navigator.getGamepads ? Array.from(navigator.getGamepads()).filter(Boolean) : [];
    if (pads.length && record.hello) {
      const p = pads[0], dz = (v) => (Math.abs(v) < 0.15 ? 0 : v), n = record.hello.action_dim;
      $("gamepad").textContent = p.id.slice(0, 32);
      const y = !!(p.buttons[3] && p.buttons[3].pressed);
      if (y && !padTakeover) setControl(!inControl());
      padTakeover = y;
      // a full stick moves a dim from rest to its bound (hello.bounds: rest, reach [down, up], low / high or null)
      const b = record.hello.bounds, cmd = command(), axes = [-dz(p.axes[1] || 0), -dz(p.axes[0] || 0), -dz(p.axes[3] || 0)];
      const within = (d, v) => Math.max(b.low[d] === null ? -Infinity : b.low[d], Math.min(b.high[d] === null ? Infinity : b.high[d], v));
      for (let d = 0; d < Math.min(3, n); d++) {
        const a = Math.max(-1, Math.min(1, axes[d]));
        if (a) cmd[d] = within(d, b.rest[d] + a * (a > 0 ? b.reach[1][d] : b.reach[0][d]));
      }
      if (n > 3 && p.buttons[0] && p.buttons[0].pressed) cmd[3] = within(3, b.rest[3] + b.reach[1][3]);
      const active = axes.some((a) => a) || (p.buttons[0] && p.buttons[0].pressed);
      const now = performance.now();
      if ((active || padWasActive) && now - padLast > 50) { device({ action: cmd }); padLast = now; padWasActive = active; }
    }
    requestAnimationFrame(pollPad);
  }
  requestAnimationFrame(pollPad);
  setInterval(() => {
    const now = performance.now(), recent = record.frameTimes.filter((t) => now - t < 2000).length;
    $("fps").textContent = (recent / 2).toFixed(1);
  }, 500);
  connect();
})();
