// genie4d capture web client: camera (getUserMedia) + IMU (DeviceMotionEvent) -> capture protocol v1 over WebSocket.
// Wire format: docs/capture_protocol.md. Every message: "G4DC", version, kind, flags, header_len, payload_len,
// JSON header, payload. Stamps are device-clock nanoseconds: performance.timeOrigin + performance.now().
"use strict";
(() => {
  const KIND = { hello: 1, frame: 2, imu: 3, bye: 4, welcome: 16, stats: 17, error: 18, summary: 19 };
  const $ = (id) => document.getElementById(id);
  const enc = new TextEncoder();
  const dec = new TextDecoder();
  const state = { ws: null, stream: null, locked: false, frames: 0, imu: 0, droppedLocal: 0, seqF: 0, seqI: 0,
                  pending: [], imuIntervalMs: null, sending: false, timer: null, imuTimer: null };
  const nowNs = () => BigInt(Math.round((performance.timeOrigin + performance.now()) * 1e6));
  const stampNs = (msSinceOrigin) => BigInt(Math.round((performance.timeOrigin + msSinceOrigin) * 1e6));
  window.genie4dCapture = state;  // exposed for tests and debugging

  // JSON cannot carry int64 exactly as a JS number beyond 2^53: stamps are sent as decimal integers in the header
  function headerWithInts(obj) {
    let s = JSON.stringify(obj, (k, v) => (typeof v === "bigint" ? "@@" + v.toString() + "@@" : v));
    return s.replace(/"@@(-?\d+)@@"/g, "$1");
  }
  function envelopeExact(kind, header, payload) {
    header = Object.assign({ type: Object.keys(KIND).find((k) => KIND[k] === kind) }, header);
    const h = enc.encode(headerWithInts(header));
    const p = payload ? new Uint8Array(payload) : new Uint8Array(0);
    const buf = new ArrayBuffer(16 + h.length + p.length);
    const dv = new DataView(buf);
    new Uint8Array(buf, 0, 4).set(enc.encode("G4DC"));
    dv.setUint8(4, 1); dv.setUint8(5, kind); dv.setUint16(6, 0, true);
    dv.setUint32(8, h.length, true); dv.setUint32(12, p.length, true);
    new Uint8Array(buf, 16, h.length).set(h);
    new Uint8Array(buf, 16 + h.length).set(p);
    return buf;
  }
  function parse(buf) {
    const dv = new DataView(buf);
    const hlen = dv.getUint32(8, true);
    return JSON.parse(dec.decode(new Uint8Array(buf, 16, hlen)));
  }
  function show() {
    $("frames").textContent = state.frames;
    $("imu").textContent = state.imu;
    $("dropped_local").textContent = state.droppedLocal;
  }
  function fail(msg) { $("error").textContent = msg; $("state").textContent = "error"; }

  function onMotion(e) {
    if (!state.locked) return;
    const a = e.accelerationIncludingGravity, r = e.rotationRate;
    if (!a || a.x === null) return;
    const d2r = Math.PI / 180;
    // W3C: rotationRate alpha/beta/gamma are about the device z/x/y axes [deg/s]
    state.pending.push([stampNs(e.timeStamp), r ? (r.beta || 0) * d2r : 0, r ? (r.gamma || 0) * d2r : 0,
                        r ? (r.alpha || 0) * d2r : 0, a.x, a.y, a.z]);
    if (e.interval) state.imuIntervalMs = e.interval;
  }
  function flushImu() {
    const ws = state.ws;
    if (!ws || ws.readyState !== 1 || state.pending.length === 0) return;
    let last = null;
    const rows = state.pending.splice(0).filter((row) => { const ok = last === null || row[0] > last; if (ok) last = row[0]; return ok; });
    const buf = new ArrayBuffer(rows.length * 32);
    const dv = new DataView(buf);
    rows.forEach((row, i) => {
      const o = i * 32;
      dv.setBigInt64(o, row[0], true);
      for (let j = 0; j < 6; j++) dv.setFloat32(o + 8 + 4 * j, row[1 + j], true);
    });
    ws.send(envelopeExact(KIND.imu, { seq: state.seqI++, count: rows.length, sent_ns: nowNs() }, buf));
    state.imu += rows.length;
    show();
  }

  async function start() {
    $("error").textContent = "";
    try {
      if (typeof DeviceMotionEvent !== "undefined" && typeof DeviceMotionEvent.requestPermission === "function") {
        const p = await DeviceMotionEvent.requestPermission();  // iOS: needs this user gesture
        if (p !== "granted") fail("motion permission denied: streaming vision-only");
      }
      window.addEventListener("devicemotion", onMotion);
      state.stream = await navigator.mediaDevices.getUserMedia(
        { video: { facingMode: "environment", width: { ideal: 1280 }, height: { ideal: 720 } }, audio: false });
    } catch (err) { fail("camera/motion unavailable: " + err + " (browsers need https or localhost)"); return; }
    const v = $("video");
    v.srcObject = state.stream;
    await v.play();
    await new Promise((ok) => (v.videoWidth ? ok() : v.addEventListener("loadedmetadata", ok, { once: true })));
    const w = v.videoWidth, h = v.videoHeight, f = (w / 2) / Math.tan((65 * Math.PI / 180) / 2);
    $("fx").value = f.toFixed(1); $("fy").value = f.toFixed(1); $("cx").value = (w / 2).toFixed(1); $("cy").value = (h / 2).toFixed(1);
    $("intrinsics").disabled = false;
    $("state").textContent = `camera ${w}x${h}: check and lock the intrinsics`;
  }

  function lock() {
    const v = $("video"), w = v.videoWidth, h = v.videoHeight;
    const cam = { model: "pinhole", width: w, height: h, fx: +$("fx").value, fy: +$("fy").value, cx: +$("cx").value,
                  cy: +$("cy").value, distortion_model: "none", distortion: [] };
    if (!(cam.fx > 0 && cam.fy > 0)) { fail("fx and fy must be > 0"); return; }
    $("intrinsics").disabled = true;
    state.locked = true;
    const scheme = location.protocol === "https:" ? "wss:" : "ws:";
    const ws = new WebSocket(`${scheme}//${location.host}/ws`);
    ws.binaryType = "arraybuffer";
    state.ws = ws;
    ws.onopen = () => {
      // the IMU rate is known only once events arrive; 0 means vision-only
      setTimeout(() => {
        const rate = state.imuIntervalMs ? Math.round(1000 / state.imuIntervalMs) : (state.pending.length ? 60 : 0);
        $("imu_rate").textContent = rate ? rate + " Hz" : "none (vision-only)";
        ws.send(envelopeExact(KIND.hello, { protocol: 1, token: $("token").value, device: navigator.userAgent.slice(0, 120),
          camera: cam, imu: { rate_hz: rate }, clock: { t_ns: nowNs(), source: "performance.now" }, frame_encoding: "jpeg" }));
      }, 300);
    };
    ws.onmessage = (ev) => {
      const m = parse(ev.data);
      if (m.type === "welcome") { $("state").textContent = "streaming (" + m.session + ")"; $("stop").disabled = false; loop(); }
      else if (m.type === "stats" || m.type === "summary") {
        $("dropped").textContent = (m.frames_dropped_backpressure || 0);
        $("published").textContent = `${m.frames_published || 0} frames / ${m.imu_published || 0} IMU`;
        window.genie4dCapture.server = m;
      } else if (m.type === "error") { fail(m.code + ": " + m.message); }
    };
    ws.onclose = (ev) => { $("state").textContent = "closed (" + ev.code + " " + ev.reason + ")"; stopLoops(); };
  }

  function loop() {
    const v = $("video"), canvas = document.createElement("canvas");
    canvas.width = v.videoWidth; canvas.height = v.videoHeight;
    const ctx = canvas.getContext("2d");
    state.imuTimer = setInterval(flushImu, 20);
    const tick = () => {
      const ws = state.ws;
      if (!ws || ws.readyState !== 1) return;
      if (state.sending || ws.bufferedAmount > 2e6) { state.droppedLocal++; show(); return; }  // never queue stale frames
      state.sending = true;
      const t = nowNs();
      ctx.drawImage(v, 0, 0);
      canvas.toBlob(async (blob) => {
        try {
          const data = await blob.arrayBuffer();
          flushImu();  // IMU up to the frame first
          ws.send(envelopeExact(KIND.frame, { seq: state.seqF++, t_ns: t, encoding: "jpeg", width: canvas.width,
                                              height: canvas.height, sent_ns: nowNs() }, data));
          state.frames++; show();
        } finally { state.sending = false; }
      }, "image/jpeg", +$("quality").value);
    };
    state.timer = setInterval(tick, 1000 / 30);
  }
  function stopLoops() { clearInterval(state.timer); clearInterval(state.imuTimer); state.timer = state.imuTimer = null; }
  function stop() {
    stopLoops();
    flushImu();
    if (state.ws && state.ws.readyState === 1)
      state.ws.send(envelopeExact(KIND.bye, { reason: "user", frames_sent: state.frames, imu_sent: state.imu }));
    $("stop").disabled = true;
  }
  const m = location.hash.match(/token=([^&]+)/);
  if (m) $("token").value = decodeURIComponent(m[1]);
  $("start").addEventListener("click", start);
  $("lock").addEventListener("click", lock);
  $("stop").addEventListener("click", stop);
})();
