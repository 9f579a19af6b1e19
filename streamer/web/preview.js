// streamer preview page: the rig's face driven by the live contractions, the input and exaggerated markers over
// it, live controls, and the stream's frame rate, latency and drops. Plain WebGL 1, no build step, no libraries.
// The stream's layout is documented in streamer/formats/wire.py.
"use strict";

(function () {
  // Everything the page knows, exposed for the curious (and for the browser test).
  const preview = {
    connected: false, hello: null, control: false,
    framesReceived: 0, lastFrame: null, gaps: 0, daemonDropped: 0, rejected: 0,
    drawCount: 0, lastDrawnFrame: null, meshMotion: 0, lastError: null,
    stats: { fps: 0, daemonMs: null, transportMs: null },
  };
  window.preview = preview;

  const hud = document.getElementById("hud");
  const message = document.getElementById("message");
  const rateInput = document.getElementById("rate");
  const rateValue = document.getElementById("rate-value");
  const neutralButton = document.getElementById("neutral");
  const neutralFrames = document.getElementById("neutral-frames");
  const regionsBox = document.getElementById("regions");
  const canvas = document.getElementById("canvas");

  // ------------------------------------------------------------------------------------------------ maths
  function perspective(fovy, aspect, near, far) {
    const f = 1 / Math.tan(fovy / 2), nf = 1 / (near - far);
    return new Float32Array([f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) * nf, -1, 0, 0, 2 * far * near * nf, 0]);
  }
  function lookAt(eye, c, up) {
    let zx = eye[0] - c[0], zy = eye[1] - c[1], zz = eye[2] - c[2];
    let l = Math.hypot(zx, zy, zz); zx /= l; zy /= l; zz /= l;
    let xx = up[1] * zz - up[2] * zy, xy = up[2] * zx - up[0] * zz, xz = up[0] * zy - up[1] * zx;
    l = Math.hypot(xx, xy, xz); xx /= l; xy /= l; xz /= l;
    const yx = zy * xz - zz * xy, yy = zz * xx - zx * xz, yz = zx * xy - zy * xx;
    return new Float32Array([xx, yx, zx, 0, xy, yy, zy, 0, xz, yz, zz, 0,
      -(xx * eye[0] + xy * eye[1] + xz * eye[2]), -(yx * eye[0] + yy * eye[1] + yz * eye[2]),
      -(zx * eye[0] + zy * eye[1] + zz * eye[2]), 1]);
  }
  function mul(a, b) {  // column-major 4x4
    const o = new Float32Array(16);
    for (let c = 0; c < 4; c++) for (let r = 0; r < 4; r++) {
      let s = 0;
      for (let k = 0; k < 4; k++) s += a[k * 4 + r] * b[c * 4 + k];
      o[c * 4 + r] = s;
    }
    return o;
  }
  // Row-major 4x4 (as on the wire) applied to a point.
  function apply(m, x, y, z) {
    return [m[0] * x + m[1] * y + m[2] * z + m[3], m[4] * x + m[5] * y + m[6] * z + m[7],
            m[8] * x + m[9] * y + m[10] * z + m[11]];
  }
  // Inverse of a rigid row-major pose: [R t] -> [R^T, -R^T t].
  function invertRigid(m) {
    const r = [m[0], m[4], m[8], m[1], m[5], m[9], m[2], m[6], m[10]];
    const t = [m[3], m[7], m[11]];
    return [r[0], r[1], r[2], -(r[0] * t[0] + r[1] * t[1] + r[2] * t[2]),
            r[3], r[4], r[5], -(r[3] * t[0] + r[4] * t[1] + r[5] * t[2]),
            r[6], r[7], r[8], -(r[6] * t[0] + r[7] * t[1] + r[8] * t[2]), 0, 0, 0, 1];
  }

  // ------------------------------------------------------------------------------------------------ WebGL
  const gl = canvas.getContext("webgl", { antialias: true, preserveDrawingBuffer: true });
  let meshProgram = null, pointProgram = null;
  const buffers = {};
  function compile(vs, fs) {
    const p = gl.createProgram();
    for (const [type, src] of [[gl.VERTEX_SHADER, vs], [gl.FRAGMENT_SHADER, fs]]) {
      const s = gl.createShader(type);
      gl.shaderSource(s, src); gl.compileShader(s);
      if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
      gl.attachShader(p, s);
    }
    gl.linkProgram(p);
    if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(p));
    return p;
  }
  if (gl) {
    meshProgram = compile(
      "attribute vec3 pos; attribute vec3 nrm; uniform mat4 mvp; varying float shade;" +
      "void main() { gl_Position = mvp * vec4(pos, 1.0);" +
      "  shade = 0.3 + 0.7 * abs(dot(normalize(nrm), normalize(vec3(0.35, 0.45, 1.0)))); }",
      "precision mediump float; varying float shade;" +
      "void main() { gl_FragColor = vec4(vec3(0.93, 0.78, 0.68) * shade, 1.0); }");
    pointProgram = compile(
      "attribute vec3 pos; uniform mat4 mvp; uniform float size;" +
      "void main() { gl_Position = mvp * vec4(pos, 1.0);" +
      "  gl_PointSize = size; }",
      "precision mediump float; uniform vec3 color;" +
      "void main() { vec2 d = gl_PointCoord - 0.5; if (dot(d, d) > 0.25) discard; gl_FragColor = vec4(color, 1.0); }");
    for (const name of ["mesh", "normals", "index", "orig", "exag"]) buffers[name] = gl.createBuffer();
    gl.enable(gl.DEPTH_TEST);
  } else {
    preview.lastError = "WebGL is not available in this browser";
  }

  // ------------------------------------------------------------------------------------------------ scene
  let mesh = null;        // {rest, basis, jaw, triangles, deformed, normals, toMesh}
  let camera = { center: [0, 0, 0], radius: 100, yaw: 0, pitch: 0 };
  let cameraSet = false;
  let latest = null;      // the newest frame message not drawn yet
  let markerCount = 0;

  function setupMesh(m) {
    const rest = new Float32Array(m.vertices);
    mesh = {
      rest, deformed: new Float32Array(rest.length), normals: new Float32Array(rest.length),
      // filled by the "basis" messages that follow the hello, one per channel (until then a channel moves nothing)
      basis: Array.from({ length: m.basis_channels || 0 }, () => ({ index: new Uint32Array(0), delta: new Float32Array(0) })),
      jaw: m.jaw || null,
      triangles: new Uint16Array(m.triangles.length), toMesh: m.to_mesh, count: m.triangles.length,
    };
    if (rest.length / 3 > 65535) { mesh.triangles = new Uint32Array(m.triangles); gl && gl.getExtension("OES_element_index_uint"); }
    mesh.triangles.set(m.triangles);
    if (mesh.jaw) mesh.jaw.weights = new Float32Array(mesh.jaw.weights);
    mesh.deformed.set(rest);
    fitCamera(rest);
    if (gl) {
      gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, buffers.index);
      gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, mesh.triangles, gl.STATIC_DRAW);
    }
  }

  function fitCamera(points) {
    const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
    for (let i = 0; i + 2 < points.length; i += 3) for (let d = 0; d < 3; d++) {
      const v = points[i + d];
      if (v === null || !isFinite(v)) continue;
      lo[d] = Math.min(lo[d], v); hi[d] = Math.max(hi[d], v);
    }
    if (!isFinite(lo[0])) return;
    camera.center = [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, (lo[2] + hi[2]) / 2];
    camera.radius = Math.max(1e-6, Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]) / 2);
    cameraSet = true;
  }

  function deform(c) {
    const out = mesh.deformed, rest = mesh.rest, n = rest.length;
    out.set(rest);
    for (let k = 0; k < mesh.basis.length; k++) {
      const q = c[k];
      if (!q) continue;
      const index = mesh.basis[k].index, delta = mesh.basis[k].delta;
      for (let i = 0; i < index.length; i++) {
        const v = 3 * index[i];
        out[v] += q * delta[3 * i]; out[v + 1] += q * delta[3 * i + 1]; out[v + 2] += q * delta[3 * i + 2];
      }
    }
    const jaw = mesh.jaw;
    if (jaw && c[jaw.channel]) {
      const a = jaw.axis, p = jaw.pivot, w = jaw.weights, angle = c[jaw.channel];
      for (let v = 0; v < n / 3; v++) {
        const th = w[v] * angle;
        if (!th) continue;
        const x = out[3 * v] - p[0], y = out[3 * v + 1] - p[1], z = out[3 * v + 2] - p[2];
        const cs = Math.cos(th), sn = Math.sin(th), dot = (a[0] * x + a[1] * y + a[2] * z) * (1 - cs);
        out[3 * v] = p[0] + x * cs + (a[1] * z - a[2] * y) * sn + a[0] * dot;
        out[3 * v + 1] = p[1] + y * cs + (a[2] * x - a[0] * z) * sn + a[1] * dot;
        out[3 * v + 2] = p[2] + z * cs + (a[0] * y - a[1] * x) * sn + a[2] * dot;
      }
    }
    let motion = 0;
    for (let i = 0; i < n; i++) motion += Math.abs(out[i] - rest[i]);
    preview.meshMotion = motion / (n / 3);
    const nr = mesh.normals, t = mesh.triangles;
    nr.fill(0);
    for (let f = 0; f < mesh.count; f += 3) {
      const i = 3 * t[f], j = 3 * t[f + 1], k = 3 * t[f + 2];
      const ux = out[j] - out[i], uy = out[j + 1] - out[i + 1], uz = out[j + 2] - out[i + 2];
      const vx = out[k] - out[i], vy = out[k + 1] - out[i + 1], vz = out[k + 2] - out[i + 2];
      const nx = uy * vz - uz * vy, ny = uz * vx - ux * vz, nz = ux * vy - uy * vx;
      for (const idx of [i, j, k]) { nr[idx] += nx; nr[idx + 1] += ny; nr[idx + 2] += nz; }
    }
  }

  // Markers to the space they are drawn in: the mesh's (head frame, then to_mesh) or, without a mesh, capture space.
  function markerPoints(values, head) {
    const pts = [];
    const toHead = mesh && head ? invertRigid(head) : null;
    for (let i = 0; i + 2 < values.length; i += 3) {
      if (values[i] === null) continue;
      let p = [values[i], values[i + 1], values[i + 2]];
      if (toHead) p = apply(toHead, p[0], p[1], p[2]);
      if (mesh && mesh.toMesh) p = apply(mesh.toMesh, p[0], p[1], p[2]);
      pts.push(p[0], p[1], p[2]);
    }
    return new Float32Array(pts);
  }

  function resize() {
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(canvas.clientWidth * dpr)), h = Math.max(1, Math.round(canvas.clientHeight * dpr));
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
  }

  function draw() {
    requestAnimationFrame(draw);
    if (!gl || !latest) return;
    const frame = latest;
    latest = null;
    resize();
    if (mesh && frame.c) deform(frame.c);
    const orig = markerPoints(frame.orig, frame.head), exag = markerPoints(frame.exag, frame.head);
    if (!cameraSet) fitCamera(orig);
    gl.viewport(0, 0, canvas.width, canvas.height);
    gl.clearColor(0.086, 0.094, 0.114, 1);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    const fov = 0.5, dist = camera.radius / Math.sin(fov / 2) * 1.05;
    const cy = Math.cos(camera.pitch), eye = [camera.center[0] + dist * Math.sin(camera.yaw) * cy,
      camera.center[1] + dist * Math.sin(camera.pitch), camera.center[2] + dist * Math.cos(camera.yaw) * cy];
    const mvp = mul(perspective(fov, canvas.width / canvas.height, dist / 20, dist * 4), lookAt(eye, camera.center, [0, 1, 0]));
    if (mesh) {
      gl.useProgram(meshProgram);
      gl.uniformMatrix4fv(gl.getUniformLocation(meshProgram, "mvp"), false, mvp);
      bindAttribute(meshProgram, "pos", buffers.mesh, mesh.deformed);
      bindAttribute(meshProgram, "nrm", buffers.normals, mesh.normals);
      gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, buffers.index);
      gl.drawElements(gl.TRIANGLES, mesh.count, mesh.triangles instanceof Uint32Array ? gl.UNSIGNED_INT : gl.UNSIGNED_SHORT, 0);
      gl.disableVertexAttribArray(gl.getAttribLocation(meshProgram, "nrm"));
    }
    gl.useProgram(pointProgram);
    gl.uniformMatrix4fv(gl.getUniformLocation(pointProgram, "mvp"), false, mvp);
    // Markers sit on (or just under) the skin: draw them over the face, the exaggerated ones smaller and on top
    // so that both show where they coincide.
    gl.disable(gl.DEPTH_TEST);
    const size = Math.max(4, Math.min(10, canvas.height / 90));
    for (const [pts, color, buffer, scale] of [[orig, [0.35, 0.63, 1.0], buffers.orig, 1.0],
                                               [exag, [1.0, 0.54, 0.24], buffers.exag, 0.65]]) {
      if (!pts.length) continue;
      gl.uniform3fv(gl.getUniformLocation(pointProgram, "color"), color);
      gl.uniform1f(gl.getUniformLocation(pointProgram, "size"), size * scale);
      bindAttribute(pointProgram, "pos", buffer, pts);
      gl.drawArrays(gl.POINTS, 0, pts.length / 3);
    }
    gl.enable(gl.DEPTH_TEST);
    preview.drawCount += 1;
    preview.lastDrawnFrame = frame.n;
  }
  function bindAttribute(program, name, buffer, data) {
    const loc = gl.getAttribLocation(program, name);
    gl.bindBuffer(gl.ARRAY_BUFFER, buffer);
    gl.bufferData(gl.ARRAY_BUFFER, data, gl.DYNAMIC_DRAW);
    gl.enableVertexAttribArray(loc);
    gl.vertexAttribPointer(loc, 3, gl.FLOAT, false, 0, 0);
  }
  requestAnimationFrame(draw);

  // Drag to turn the head; double-click to face it again.
  let drag = null;
  canvas.addEventListener("pointerdown", (e) => { drag = [e.clientX, e.clientY, camera.yaw, camera.pitch]; });
  window.addEventListener("pointerup", () => { drag = null; });
  window.addEventListener("pointermove", (e) => {
    if (!drag) return;
    camera.yaw = drag[2] - (e.clientX - drag[0]) * 0.01;
    camera.pitch = Math.max(-1.2, Math.min(1.2, drag[3] + (e.clientY - drag[1]) * 0.01));
  });
  canvas.addEventListener("dblclick", () => { camera.yaw = 0; camera.pitch = 0; });

  // ------------------------------------------------------------------------------------------------ stream
  let socket = null;
  const arrivals = [], daemonMs = [], transportMs = [];

  function send(obj) {
    if (socket && socket.readyState === WebSocket.OPEN && preview.control) socket.send(JSON.stringify(obj));
  }

  function onBasis(b) {
    // One channel's displacement per unit contraction (sparse), sent after the hello.
    if (!mesh || !(b.channel >= 0 && b.channel < mesh.basis.length)) return;
    mesh.basis[b.channel] = { index: Uint32Array.from(b.index), delta: new Float32Array(b.delta) };
    preview.basisReceived = (preview.basisReceived || 0) + 1;
  }

  function onHello(h) {
    preview.hello = h;
    preview.control = h.control;
    cameraSet = false;
    mesh = null;
    if (h.mesh) setupMesh(h.mesh);
    markerCount = h.markers.length;
    for (const el of [rateInput, neutralButton, neutralFrames]) el.disabled = !h.control;
    message.textContent = h.control ? "" : "read only: this page may watch but not control the daemon";
    regionsBox.textContent = "";
    for (const region of Object.keys(h.regions || {})) {
      const label = document.createElement("label");
      const input = document.createElement("input");
      Object.assign(input, { type: "range", min: "0", max: "3", step: "0.05", disabled: !h.control });
      input.dataset.region = region;
      label.textContent = "Θ " + region + ": ";
      const value = document.createElement("b");
      label.appendChild(value);
      input.addEventListener("input", () => {
        value.textContent = Number(input.value).toFixed(2);
        send({ type: "set_region_rate", region, value: Number(input.value) });
      });
      regionsBox.appendChild(label);
      regionsBox.appendChild(input);
    }
    // Several performers: a picker that reloads the page on the chosen one (its own stream, hello and face).
    const picker = document.getElementById("performer");
    const performers = h.performers || [];
    document.getElementById("performers").hidden = performers.length < 2;
    picker.textContent = "";
    for (const name of performers) {
      const option = document.createElement("option");
      option.value = option.textContent = name;
      option.selected = name === h.performer;
      picker.appendChild(option);
    }
    picker.onchange = () => {
      const query = new URLSearchParams(location.search);
      query.set("performer", picker.value);
      location.search = query.toString();
    };
    onState(h.state);
  }

  function onState(state) {
    if (!state) return;
    if (typeof state.rate === "number" && document.activeElement !== rateInput) rateInput.value = state.rate;
    rateValue.textContent = typeof state.rate === "number" ? state.rate.toFixed(2) : "–";
    for (const input of regionsBox.querySelectorAll("input")) {
      const theta = (state.region_rates || {})[input.dataset.region];
      const shown = theta === undefined ? state.rate : theta;
      if (document.activeElement !== input) input.value = shown;
      input.previousSibling.lastChild.textContent = Number(shown).toFixed(2);
    }
    if (state.capturing_neutral) message.textContent = "capturing neutral: " + state.capturing_neutral + " frames left";
  }

  function onFrame(f) {
    const now = performance.now();
    preview.framesReceived += 1;
    if (preview.lastFrame !== null && f.n > preview.lastFrame.n + 1) preview.gaps += f.n - preview.lastFrame.n - 1;
    preview.lastFrame = f;
    latest = f;
    arrivals.push(now);
    daemonMs.push(f.end_to_end_ms);
    transportMs.push(Date.now() - f.sent * 1000);
    while (arrivals.length && arrivals[0] < now - 1000) { arrivals.shift(); daemonMs.shift(); transportMs.shift(); }
  }

  function median(values) {
    if (!values.length) return null;
    const s = values.slice().sort((a, b) => a - b);
    return s[Math.floor(s.length / 2)];
  }

  function connect() {
    // The page's own query carries the control token (printed by the daemon when it listens beyond loopback) and
    // the performer to show; both go on to the stream.
    const query = new URLSearchParams(location.search);
    const params = new URLSearchParams();
    if (query.get("token")) params.set("token", query.get("token"));
    if (query.get("performer")) params.set("performer", query.get("performer"));
    const suffix = params.toString() ? "?" + params.toString() : "";
    socket = new WebSocket((location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/stream" + suffix);
    socket.onopen = () => { preview.connected = true; };
    socket.onclose = () => {
      preview.connected = false;
      for (const el of [rateInput, neutralButton, neutralFrames]) el.disabled = true;
      setTimeout(connect, 1000);
    };
    socket.onmessage = (event) => {
      const m = JSON.parse(event.data);
      if (m.type === "frame") onFrame(m);
      else if (m.type === "hello") onHello(m);
      else if (m.type === "basis") onBasis(m);
      else if (m.type === "state") onState(m.state);
      else if (m.type === "status") {
        preview.daemonDropped = m.dropped;
        preview.rejected = Object.values(m.status.rejected || {}).reduce((a, b) => a + b, 0);
      } else if (m.type === "error") { message.textContent = m.problem; preview.lastError = m.problem; }
      else if (m.type === "ack" && m.request && m.request.type === "capture_neutral") {
        message.textContent = "neutral capture started";
      }
    };
  }

  rateInput.addEventListener("input", () => {
    rateValue.textContent = Number(rateInput.value).toFixed(2);
    send({ type: "set_rate", value: Number(rateInput.value) });
  });
  neutralButton.addEventListener("click", () => {
    send({ type: "capture_neutral", frames: Math.max(1, Math.round(Number(neutralFrames.value) || 30)) });
  });

  setInterval(() => {
    const s = preview.stats;
    s.fps = arrivals.length;
    s.daemonMs = median(daemonMs);
    s.transportMs = median(transportMs);
    const f = preview.lastFrame;
    hud.textContent = !preview.connected ? "connecting…" :
      `frame ${f ? f.n : "–"}   ${s.fps} fps\n` +
      `latency: daemon ${s.daemonMs === null ? "–" : s.daemonMs.toFixed(2)} ms, ` +
      `to page ${s.transportMs === null ? "–" : s.transportMs.toFixed(1)} ms\n` +
      `drops: ${preview.gaps} missed, ${preview.daemonDropped} queue, ${preview.rejected} rejected input` +
      (preview.lastError ? "\n" + preview.lastError : "");
  }, 250);

  connect();
})();
