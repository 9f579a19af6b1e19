// streamer preview page: the rig's face warped through the input markers and through the exaggerated markers (the
// marker views) beside the face the muscle solve makes of the exaggerated markers (the muscle view), one camera for
// all, the markers over each, how much each region is exaggerated now, live controls, and the stream's frame rate,
// latency and drops. Plain WebGL 1, no build step, no libraries. Two Workers do the rest: stream.js reads the stream,
// face.js makes the faces' shapes; this thread draws them. The stream's layout is documented in
// streamer/formats/wire.py.
"use strict";

(function () {
  // Everything the page knows, exposed for the curious (and for the browser test).
  const preview = {
    connected: false, hello: null, control: false,
    framesReceived: 0, lastFrame: null, gaps: 0, daemonDropped: 0, rejected: 0, outputProblems: [],
    drawCount: 0, lastDrawnFrame: null, meshMotion: 0, lastError: null,
    missedFrames: [],   // the frame numbers missing from the stream (the first MISSED_KEPT of them)
    stats: { fps: 0, drawFps: 0, clockHz: 0, daemonMs: null, transportMs: null, renderScale: 1, drawMs: null,
             computeMs: null, phases: {} },
  };
  const MISSED_KEPT = 1000;
  window.preview = preview;

  const hud = document.getElementById("hud");
  const message = document.getElementById("message");
  const rateInput = document.getElementById("rate");
  const rateValue = document.getElementById("rate-value");
  const neutralButton = document.getElementById("neutral");
  const neutralFrames = document.getElementById("neutral-frames");
  const regionsBox = document.getElementById("regions");
  const regionControls = new Map();   // region -> its value text and "follow Θ" button
  const canvas = document.getElementById("canvas");
  const captions = document.getElementById("captions");
  const gainsCanvas = document.getElementById("gains");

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
  // ------------------------------------------------------------------------------------------------ WebGL
  // A software rasteriser (SwiftShader in a browser without a GPU, Mesa's llvmpipe) draws a multisampled canvas
  // about 2.5 times slower than a plain one, so there the canvas is not multisampled; a GPU keeps its antialiasing.
  // `?antialias=1` or `=0` in the page's address decides instead. The renderer's name comes from a throwaway
  // context: the attributes of the page's own are fixed when it is made.
  function rendererName() {
    const probe = document.createElement("canvas").getContext("webgl");
    if (!probe) return "";
    const info = probe.getExtension("WEBGL_debug_renderer_info");
    const name = String(probe.getParameter(info ? info.UNMASKED_RENDERER_WEBGL : probe.RENDERER));
    const lose = probe.getExtension("WEBGL_lose_context");
    if (lose) lose.loseContext();
    return name;
  }
  const renderer = rendererName();
  const software = /swiftshader|llvmpipe|softpipe|software|basic render/i.test(renderer);
  preview.renderer = { name: renderer, software };
  // preserveDrawingBuffer off: the browser may hand the drawn buffer to the compositor instead of copying it.
  const antialiasAsked = new URLSearchParams(location.search).get("antialias");
  const gl = canvas.getContext("webgl", { antialias: antialiasAsked === null ? !software : antialiasAsked === "1",
                                          preserveDrawingBuffer: false });
  if (gl) preview.renderer.antialias = gl.getContextAttributes().antialias;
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
    // Smooth shading: the vertex normals (area-weighted over the triangles round each vertex, recomputed every
    // frame from the deformed mesh) lit at each vertex and blended across each triangle (Gouraud: a software
    // renderer such as headless Chromium's draws a lit pixel several times slower), a key light over the camera's
    // shoulder, a fill from below, a soft highlight; the vertices' own colours (skin, eyes).
    meshProgram = compile(
      "attribute vec3 pos; attribute vec3 nrm; attribute vec3 col; uniform mat4 mvp; uniform mat4 view;" +
      "varying vec3 c;" +
      "void main() { gl_Position = mvp * vec4(pos, 1.0); vec3 nn = normalize((view * vec4(nrm, 0.0)).xyz);" +
      "  vec3 v = normalize(-(view * vec4(pos, 1.0)).xyz); if (dot(nn, v) < 0.0) nn = -nn;" +
      "  vec3 key = normalize(vec3(0.4, 0.55, 1.0)); vec3 fill = normalize(vec3(-0.5, -0.3, 0.8));" +
      "  float d = 0.22 + 0.68 * max(dot(nn, key), 0.0) + 0.18 * max(dot(nn, fill), 0.0);" +
      "  float s = pow(max(dot(nn, normalize(key + v)), 0.0), 24.0) * 0.12;" +
      "  c = col * d + vec3(s); }",
      "precision mediump float; varying vec3 c; uniform float alpha;" +
      "void main() { gl_FragColor = vec4(c, alpha); }");
    pointProgram = compile(
      "attribute vec3 pos; uniform mat4 mvp; uniform float size;" +
      "void main() { gl_Position = mvp * vec4(pos, 1.0);" +
      "  gl_PointSize = size; }",
      "precision mediump float; uniform vec3 color;" +
      "void main() { vec2 d = gl_PointCoord - 0.5; if (dot(d, d) > 0.25) discard; gl_FragColor = vec4(color, 1.0); }");
    for (const name of ["colors", "index", "orig", "exag"]) buffers[name] = gl.createBuffer();
    gl.enable(gl.DEPTH_TEST);
  } else {
    preview.lastError = "WebGL is not available in this browser";
  }

  // ------------------------------------------------------------------------------------------------ scene
  // mesh: {rest, colors, triangles, count, warp}: what the page needs to draw the faces; their shapes are made by
  // the faces' worker (face.js) from the hello's mesh, the basis and the warp.
  let mesh = null;
  // One camera for every view: orbit by dragging, zoom with the wheel, double-click to face the head again.
  let camera = { center: [0, 0, 0], radius: 100, yaw: 0, pitch: 0, zoom: 1 };
  let cameraSet = false;
  let latest = null;      // the newest frame message not handed to the faces' worker yet
  // The faces side by side: the input and the exaggerated markers warping the mesh (the marker views), and the
  // exaggerated markers as the muscle solve reproduces them (the muscle view).
  const VIEWS = [
    { name: "input", drive: "markers", source: "orig", caption: "input · markers", show: "show-input" },
    { name: "markers", drive: "markers", source: "exag", caption: "exaggerated · markers", show: "show-markers" },
    { name: "muscles", drive: "muscles", source: "exag", caption: "exaggerated · muscles", show: "show-muscles" },
  ];
  // `?views=markers` (names, comma-separated) shows only those faces when the page opens, as if the other check
  // boxes had been cleared: a stage machine's bookmark of the one face its performer watches (one face is a third
  // of a software rasteriser's work: docs/preview.md, Drawing at the stream's rate).
  const viewsAsked = new URLSearchParams(location.search).get("views");
  if (viewsAsked !== null) {
    const asked = new Set(viewsAsked.split(",").map((name) => name.trim()));
    for (const v of VIEWS) document.getElementById(v.show).checked = asked.has(v.name);
  }
  preview.views = VIEWS.map((v) => ({ name: v.name, visible: document.getElementById(v.show).checked, drawn: 0 }));
  preview.camera = camera;

  function setupMesh(m) {
    const rest = new Float32Array(m.vertices);
    const n = rest.length / 3;
    mesh = { rest, count: m.triangles.length, colors: new Float32Array(m.colors || []), warp: !!m.warp,
             triangles: new Uint16Array(m.triangles.length) };
    preview.renderer.triangles = { drawn: m.triangles.length / 3, full: m.triangles.length / 3 };
    if (!m.colors) for (let i = 0; i < n; i++) mesh.colors.set([0.93, 0.78, 0.68], 3 * i);
    if (n > 65535) { mesh.triangles = new Uint32Array(m.triangles); gl && gl.getExtension("OES_element_index_uint"); }
    mesh.triangles.set(m.triangles);
    for (const v of VIEWS) {
      if (gl) {
        // Each face its own buffers, allocated once and overwritten in place every frame (bufferSubData): no
        // reallocation, and no face's upload waits on the draw of the face before it in a shared buffer.
        v.buffers = { pos: gl.createBuffer(), nrm: gl.createBuffer() };
        for (const name of ["pos", "nrm"]) {
          gl.bindBuffer(gl.ARRAY_BUFFER, v.buffers[name]);
          gl.bufferData(gl.ARRAY_BUFFER, rest.byteLength, gl.DYNAMIC_DRAW);
        }
        // the rest face until its first shape comes (normals pointing at the camera)
        gl.bindBuffer(gl.ARRAY_BUFFER, v.buffers.pos);
        gl.bufferSubData(gl.ARRAY_BUFFER, 0, rest);
        const normals = new Float32Array(rest.length);
        for (let i = 2; i < normals.length; i += 3) normals[i] = 1;
        gl.bindBuffer(gl.ARRAY_BUFFER, v.buffers.nrm);
        gl.bufferSubData(gl.ARRAY_BUFFER, 0, normals);
      }
    }
    fitCamera(rest);
    if (gl) {
      gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, buffers.index);
      gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, mesh.triangles, gl.STATIC_DRAW);
      gl.bindBuffer(gl.ARRAY_BUFFER, buffers.colors);
      gl.bufferData(gl.ARRAY_BUFFER, mesh.colors, gl.STATIC_DRAW);
    }
  }

  // A lighter mesh on a software rasteriser (lighter.js: about a third of the triangles, over the same vertices),
  // where each triangle costs about a microsecond whatever its pixels; a GPU draws the full mesh. `?mesh=full` or
  // `?mesh=light` decides instead. The full mesh is drawn until the lighter one is made (once, in the faces' worker).
  const LIGHTER_SHARE = 1 / 3;
  const meshAsked = new URLSearchParams(location.search).get("mesh");
  const LIGHTER = meshAsked === null ? software : meshAsked === "light";
  function useTriangles(triangles, ms) {
    if (!mesh || !gl) return;
    mesh.triangles = mesh.triangles instanceof Uint32Array ? triangles : Uint16Array.from(triangles);
    mesh.count = triangles.length;
    gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, buffers.index);
    gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, mesh.triangles, gl.STATIC_DRAW);
    preview.renderer.triangles.drawn = triangles.length / 3;
    preview.renderer.triangles.madeMs = ms;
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

  // Markers K*3 (NaN where missing) packed without the missing ones, for drawing.
  function packed(points) {
    const pts = [];
    for (let i = 0; i + 2 < points.length; i += 3) if (isFinite(points[i])) pts.push(points[i], points[i + 1], points[i + 2]);
    return new Float32Array(pts);
  }

  // ------------------------------------------------------------------------------------------------ the faces' worker
  // The faces' shapes are made in a Worker (face.js): the page hands it the newest frame whenever it is idle, it
  // answers with each face's vertices and normals (moved, not copied), which the next tick of the frame clock
  // uploads and draws; the arrays go back to the worker for reuse once the next answer is drawn (the last drawn
  // are kept for viewVertices). So frame n + 1's shapes are made while this thread draws frame n, and the worker
  // never works through a backlog: what it is handed is always the newest frame received.
  const faceWorker = new Worker("face.js");
  const faceWork = { generation: 0, ready: false, busy: false, sentAt: 0, frame: null, shown: null, estimateMs: 0 };
  let answer = null;     // the newest answer not drawn yet
  let drawn = null;      // the answer drawn last
  faceWorker.onmessage = (event) => {
    const m = event.data;
    if (m.type === "lighter") { if (m.generation === faceWork.generation) useTriangles(m.triangles, m.ms); return; }
    if (m.type !== "faces") return;
    faceWork.busy = false;
    if (m.error) preview.lastError = "faces' worker: " + m.error;   // that frame is not drawn; the next one is
    else if (m.generation === faceWork.generation) {
      const took = performance.now() - faceWork.sentAt;
      faceWork.estimateMs = faceWork.estimateMs ? 0.8 * faceWork.estimateMs + 0.2 * took : took;
      m.frame = faceWork.frame;
      m.shown = faceWork.shown;
      if (answer) giveBack(answer);          // never drawn: a newer one came first
      answer = m;
    }
    feedFaces();
  };
  // An error in the worker is the page's: raised here too (the browser tests collect the page's errors).
  faceWorker.onerror = (event) => {
    preview.lastError = "faces' worker: " + event.message;
    faceWork.busy = false;              // whatever it was shaping is not coming: hand it the next frame
    setTimeout(() => { throw new Error(preview.lastError); });
  };
  function giveBack(done) {
    const arrays = [];
    for (const v of done.views) arrays.push(v.vertices, v.normals);
    faceWorker.postMessage({ type: "spare", arrays }, arrays.map((a) => a.buffer));
  }
  function shownViews() {
    return VIEWS.filter((v) => document.getElementById(v.show).checked && (mesh || v.name !== "muscles")
                               && (v.drive !== "markers" || (mesh && mesh.warp) || !mesh));
  }
  // The newest frame to the worker if it is idle. While an answer waits for the next tick, the next frame starts
  // only if it could not be ready before that tick anyway (the worker's time is learnt as it goes): a frame the
  // worker shapes is a frame drawn.
  function feedFaces() {
    if (!faceWork.ready || faceWork.busy || !latest) return;
    if (answer) {
      const untilTick = clock.last === null ? Infinity : clock.last + clock.period - performance.now();
      if (!(untilTick < faceWork.estimateMs)) return;
    }
    const frame = latest;
    latest = null;
    Object.assign(faceWork, { busy: true, frame, shown: shownViews().map((v) => v.name), sentAt: performance.now() });
    faceWorker.postMessage({ type: "frame", generation: faceWork.generation, frame, views: faceWork.shown });
  }

  // ------------------------------------------------------------------------------------------------ gains
  // How much each region is exaggerated now (the faces' worker's figure: the exaggerated markers' distance from the
  // rest marker points over the input's, summed over the region's markers, in the rig's frame; "still" below half a
  // millimetre of input motion), with the last few seconds of it.
  const GAIN_HISTORY = 240;
  const gainHistory = {};
  preview.gains = {};
  function updateGains(gains) {
    for (const [region, gain] of Object.entries(gains)) {
      preview.gains[region] = gain;
      const h = gainHistory[region] || (gainHistory[region] = []);
      h.push(gain);
      if (h.length > GAIN_HISTORY) h.shift();
    }
  }
  function drawGains() {
    const c = gainsCanvas, g = c.getContext("2d"), regions = Object.keys(preview.gains);
    const rowH = 22, width = c.clientWidth || 240;
    const dpr = window.devicePixelRatio || 1;
    c.height = Math.max(1, regions.length * rowH * dpr); c.width = width * dpr;
    c.style.height = regions.length * rowH + "px";
    g.scale(dpr, dpr);
    g.font = "11px system-ui, sans-serif";
    regions.forEach((region, i) => {
      const y = i * rowH, gain = preview.gains[region], h = gainHistory[region] || [];
      g.fillStyle = "#d8dbe2"; g.fillText(region, 0, y + 14);
      const x0 = 64, barW = 70, max = 3;
      g.fillStyle = "#2c3038"; g.fillRect(x0, y + 5, barW, 11);
      if (gain !== null) { g.fillStyle = "#ff8a3d"; g.fillRect(x0, y + 5, barW * Math.min(gain, max) / max, 11); }
      g.fillStyle = "#5aa0ff"; g.fillRect(x0 + barW / max - 1, y + 3, 2, 15);   // Θ = 1: no exaggeration
      g.fillStyle = "#d8dbe2"; g.fillText(gain === null ? "still" : "×" + gain.toFixed(2), x0 + barW + 4, y + 14);
      // the sparkline: the last few seconds of this region's gain
      const sx = x0 + barW + 44, sw = width - sx - 2;
      g.strokeStyle = "#ff8a3d"; g.lineWidth = 1; g.beginPath();
      let started = false;
      h.forEach((v, t) => {
        if (v === null) { started = false; return; }
        const px = sx + sw * t / GAIN_HISTORY, py = y + 18 - 14 * Math.min(v, max) / max;
        if (started) g.lineTo(px, py); else { g.moveTo(px, py); started = true; }
      });
      g.stroke();
    });
  }

  // ------------------------------------------------------------------------------------------------ drawing
  // The frame clock and the render scale. requestAnimationFrame calls draw at the display's rate (60 Hz in headless
  // Chromium), and draw draws the newest frame received, if there is one. A software rasteriser's time per frame
  // grows with the canvas's pixels: when drawn frames come later than the clock's period, the canvas is drawn at a
  // lower resolution (the browser scales it up to its place), down to MIN_SCALE of its CSS size, and back up when
  // there is time again. `?scale=S` in the page's address fixes the scale instead.
  const MIN_SCALE = 0.7, MAX_PIXEL_RATIO = 2, ADAPT_EVERY = 15;
  const fixedScale = Number(new URLSearchParams(location.search).get("scale")) || null;
  let renderScale = fixedScale ? Math.min(1, Math.max(0.1, fixedScale)) : 1;
  const clock = { last: null, period: Infinity, ticks: [], drew: false, lateness: [] };
  function tick(now) {
    if (clock.last !== null) {
      const interval = now - clock.last;
      // the period: the shortest interval seen (the page starts idle, at the clock's own rate), creeping up slowly
      // so that a slower display (the window moved to another screen) is learnt within minutes
      clock.period = Math.min(interval, clock.period * 1.0002);
      if (clock.drew && interval < 1000) clock.lateness.push(interval / clock.period);   // not a hidden tab's pause
    }
    clock.last = now;
    clock.drew = false;
    clock.ticks.push(now);
    while (clock.ticks[0] < now - 1000) clock.ticks.shift();
    preview.stats.clockHz = clock.ticks.length;
    if (clock.lateness.length >= ADAPT_EVERY) {
      const late = clock.lateness.reduce((a, b) => a + b, 0) / clock.lateness.length;
      clock.lateness.length = 0;
      if (!fixedScale) {
        if (late > 1.25) renderScale = Math.max(MIN_SCALE, renderScale * 0.85);
        else if (late < 1.08) renderScale = Math.min(1, renderScale * 1.1);
      }
    }
  }
  function resize() {
    const ratio = Math.min(window.devicePixelRatio || 1, MAX_PIXEL_RATIO) * renderScale;
    const w = Math.max(1, Math.round(canvas.clientWidth * ratio));
    const h = Math.max(1, Math.round(canvas.clientHeight * ratio));
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
    preview.stats.renderScale = renderScale;
  }

  // The time per drawn frame, by step (ms, summed over the faces, a running mean over about the last 20 drawn
  // frames): the faces' worker's steps as it reports them, this thread's own ("upload", "gl").
  let lapStart = 0, laps = {};
  function lap(name) {
    const now = performance.now();
    laps[name] = (laps[name] || 0) + now - lapStart;
    lapStart = now;
  }
  function foldLaps(more) {
    const phases = preview.stats.phases;
    Object.assign(laps, more);
    for (const name in laps) {
      phases[name] = phases[name] === undefined ? laps[name] : 0.95 * phases[name] + 0.05 * laps[name];
    }
    laps = {};
  }

  let drawTimes = [], captionsShown = "";
  // At each tick of the frame clock: the worker's newest answer, if one came since the last tick, uploaded and
  // drawn.
  function draw(now) {
    requestAnimationFrame(draw);
    tick(now);
    if (!gl || !answer) { feedFaces(); return; }
    const done = answer, frame = done.frame;
    answer = null;
    clock.drew = true;
    const drawStart = lapStart = performance.now();
    resize();
    const orig = done.orig, exag = done.exag;
    if (!cameraSet) fitCamera(orig);
    const shown = VIEWS.filter((v) => done.shown.includes(v.name));
    if (mesh) {
      for (const face of done.views) {
        const v = VIEWS.find((x) => x.name === face.name);
        v.heldMm = face.heldMm;
        gl.bindBuffer(gl.ARRAY_BUFFER, v.buffers.pos);
        gl.bufferSubData(gl.ARRAY_BUFFER, 0, face.vertices);
        gl.bindBuffer(gl.ARRAY_BUFFER, v.buffers.nrm);
        gl.bufferSubData(gl.ARRAY_BUFFER, 0, face.normals);
      }
      if (done.motion !== null) preview.meshMotion = done.motion;
      if (mesh.warp && preview.hello) updateGains(done.gains);
    }
    lap("upload");
    gl.viewport(0, 0, canvas.width, canvas.height);
    gl.clearColor(0.086, 0.094, 0.114, 1);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    const cellW = Math.floor(canvas.width / Math.max(1, shown.length));
    const fov = 0.5, dist = camera.radius / Math.sin(fov / 2) * 1.05 / camera.zoom;
    const cy = Math.cos(camera.pitch), eye = [camera.center[0] + dist * Math.sin(camera.yaw) * cy,
      camera.center[1] + dist * Math.sin(camera.pitch), camera.center[2] + dist * Math.cos(camera.yaw) * cy];
    const view = lookAt(eye, camera.center, [0, 1, 0]);
    const mvp = mul(perspective(fov, cellW / canvas.height, dist / 20, dist * 4), view);
    preview.lastMvp = Array.from(mvp);
    // The faces: one program, its uniforms set once (every face has the same camera, each in its own viewport).
    if (mesh) {
      gl.useProgram(meshProgram);
      gl.uniformMatrix4fv(uniform(meshProgram, "mvp"), false, mvp);
      gl.uniformMatrix4fv(uniform(meshProgram, "view"), false, view);
      gl.uniform1f(uniform(meshProgram, "alpha"), 1.0);
      bindAttribute(meshProgram, "col", buffers.colors, null);
      gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, buffers.index);
      const indexType = mesh.triangles instanceof Uint32Array ? gl.UNSIGNED_INT : gl.UNSIGNED_SHORT;
      shown.forEach((v, i) => {
        gl.viewport(i * cellW, 0, cellW, canvas.height);
        bindAttribute(meshProgram, "pos", v.buffers.pos, null);
        bindAttribute(meshProgram, "nrm", v.buffers.nrm, null);
        gl.drawElements(gl.TRIANGLES, mesh.count, indexType, 0);
      });
      for (const a of ["nrm", "col"]) gl.disableVertexAttribArray(gl.getAttribLocation(meshProgram, a));
    }
    // Markers sit on the skin: drawn over the face, each face its own (the input face the input markers, blue;
    // the exaggerated faces the exaggerated markers, orange), so a marker off the skin shows the face missing it.
    gl.useProgram(pointProgram);
    gl.uniformMatrix4fv(uniform(pointProgram, "mvp"), false, mvp);
    // a marker's size on the screen the same at every render scale (as drawn at the full scale)
    const fullHeight = canvas.height / renderScale;
    gl.uniform1f(uniform(pointProgram, "size"), Math.max(5, Math.min(10, fullHeight / 80)) * renderScale);
    gl.disable(gl.DEPTH_TEST);
    const points = { orig: packed(orig), exag: packed(exag) }, uploaded = {};
    shown.forEach((v, i) => {
      const pts = points[v.source];
      if (!pts.length) return;
      gl.viewport(i * cellW, 0, cellW, canvas.height);
      gl.uniform3fv(uniform(pointProgram, "color"), v.source === "orig" ? [0.35, 0.63, 1.0] : [1.0, 0.54, 0.24]);
      bindAttribute(pointProgram, "pos", buffers[v.source], uploaded[v.source] ? null : pts, true);
      uploaded[v.source] = true;
      gl.drawArrays(gl.POINTS, 0, pts.length / 3);
    });
    gl.enable(gl.DEPTH_TEST);
    lap("gl");
    foldLaps(done.phases);
    // The captions under the faces, rebuilt only when the faces shown change (a DOM change costs a layout).
    const names = shown.map((v) => v.name).join(" ");
    if (names !== captionsShown) {
      captionsShown = names;
      captions.textContent = "";
      shown.forEach((v, i) => {
        const label = document.createElement("div");
        label.className = "caption";
        label.textContent = v.caption;
        label.style.left = (100 * i / shown.length) + "%";
        label.style.width = (100 / shown.length) + "%";
        captions.appendChild(label);
      });
    }
    for (const pv of preview.views) {
      const v = shown.find((x) => x.name === pv.name);
      pv.visible = !!v;
      if (pv.visible) pv.drawn += 1;
      pv.heldMm = v ? v.heldMm || 0 : 0;     // torn skin held back on this face, the largest vertex move
    }
    preview.stats.drawMs = performance.now() - drawStart;   // this thread's work for a drawn frame: upload, GL calls
    preview.stats.computeMs = done.ms;                        // the faces' worker's for it: the shapes
    preview.rigMarkers = { orig: Array.from(orig, (x) => isFinite(x) ? x : null),
                           exag: Array.from(exag, (x) => isFinite(x) ? x : null) };
    preview.drawCount += 1;
    preview.lastDrawnFrame = frame.n;
    preview.lastDrawn = frame;
    const end = performance.now();
    drawTimes.push(end);
    while (drawTimes.length && drawTimes[0] < end - 1000) drawTimes.shift();
    preview.stats.drawFps = drawTimes.length;
    if (drawn) giveBack(drawn);
    drawn = done;
    feedFaces();
  }
  // A view's mesh as last drawn, for the browser test (and the curious): a plain array of x, y, z (null if the
  // last frame drawn did not shape it).
  preview.viewVertices = (name) => {
    const face = drawn && drawn.views.find((x) => x.name === name);
    return face ? Array.from(face.vertices) : null;
  };
  function uniform(program, name) {   // looked up once per program
    const known = program.locations || (program.locations = {});
    return name in known ? known[name] : (known[name] = gl.getUniformLocation(program, name));
  }
  // Attribute `name` read from `buffer`; `data`, if given, written into it first: in place (the buffer was sized
  // for it at setup) unless `resize` says its length may change (the markers: a missing one is left out).
  function bindAttribute(program, name, buffer, data, resize) {
    const loc = gl.getAttribLocation(program, name);
    gl.bindBuffer(gl.ARRAY_BUFFER, buffer);
    if (data && resize) gl.bufferData(gl.ARRAY_BUFFER, data, gl.DYNAMIC_DRAW);
    else if (data) gl.bufferSubData(gl.ARRAY_BUFFER, 0, data);
    gl.enableVertexAttribArray(loc);
    gl.vertexAttribPointer(loc, 3, gl.FLOAT, false, 0, 0);
  }
  requestAnimationFrame(draw);
  setInterval(drawGains, 100);

  // Drag to orbit (every view turns together), the wheel to zoom, double-click to face the head again.
  let drag = null;
  canvas.addEventListener("pointerdown", (e) => { drag = [e.clientX, e.clientY, camera.yaw, camera.pitch]; });
  window.addEventListener("pointerup", () => { drag = null; });
  window.addEventListener("pointermove", (e) => {
    if (!drag) return;
    camera.yaw = drag[2] - (e.clientX - drag[0]) * 0.01;
    camera.pitch = Math.max(-1.2, Math.min(1.2, drag[3] + (e.clientY - drag[1]) * 0.01));
  });
  canvas.addEventListener("wheel", (e) => {
    e.preventDefault();
    camera.zoom = Math.max(0.5, Math.min(6, camera.zoom * Math.exp(-e.deltaY * 0.001)));
  }, { passive: false });
  canvas.addEventListener("dblclick", () => { camera.yaw = 0; camera.pitch = 0; camera.zoom = 1; });

  // ------------------------------------------------------------------------------------------------ stream
  // The WebSocket stream is read by a Worker of the page (stream.js), which parses and counts every frame as it
  // arrives, however long a draw holds this thread; a frame handed over here is only kept as the newest.
  const stream = new Worker("stream.js");

  function send(obj) {
    if (preview.connected && preview.control) stream.postMessage({ type: "send", message: obj });
  }

  // The hello's bulk data, one channel's basis or one marker's column of the warp at a time (already typed by the
  // stream's worker), handed on to the faces' worker (moved, not copied); counted here.
  function onBulk(m, key, count, arrays) {
    if (!mesh || !(m[key] >= 0 && m[key] < count)) return false;
    faceWorker.postMessage(Object.assign(m, { generation: faceWork.generation }),
                           arrays.filter((a) => ArrayBuffer.isView(a)).map((a) => a.buffer));
    return true;
  }
  function onBasis(b) {
    const hello = preview.hello.mesh;
    if (onBulk(b, "channel", hello.basis_channels || 0, [b.index, b.delta])) preview.basisReceived += 1;
  }
  function onWarp(m) {
    const hello = preview.hello.mesh;
    if (onBulk(m, "marker", hello.warp ? hello.warp.markers.length : 0, [m.index, m.weight])) preview.warpReceived += 1;
  }

  function onHello(h) {
    preview.hello = h;
    preview.control = h.control;
    cameraSet = false;
    mesh = null;
    if (h.mesh) setupMesh(h.mesh);
    preview.basisReceived = preview.warpReceived = 0;
    // The faces' worker starts again on this mesh; what it was doing, and what it answered, was for the last one.
    faceWork.generation += 1;
    faceWork.ready = true;
    faceWork.busy = false;
    answer = drawn = null;
    latest = null;
    faceWorker.postMessage({ type: "mesh", generation: faceWork.generation, mesh: h.mesh || null, markers: h.markers,
                             regions: h.regions || {}, lighter: LIGHTER ? LIGHTER_SHARE : null,
                             views: VIEWS.map((v) => ({ name: v.name, drive: v.drive, source: v.source })) });
    for (const el of [rateInput, neutralButton, neutralFrames]) el.disabled = !h.control;
    message.textContent = h.control ? "" : "read only: this page may watch but not control the daemon";
    regionsBox.textContent = "";
    regionControls.clear();
    for (const region of Object.keys(h.regions || {})) {
      const label = document.createElement("label");
      const input = document.createElement("input");
      Object.assign(input, { type: "range", min: "0", max: "4", step: "0.05", disabled: !h.control });
      input.dataset.region = region;
      label.textContent = "Θ " + region + ": ";
      const value = document.createElement("b");
      label.appendChild(value);
      // Shown while the region has a rate of its own: back to following the global Θ. Beside the label, not in
      // it: a label without "for" hands its clicks to the first control inside it.
      const follow = document.createElement("button");
      Object.assign(follow, { type: "button", textContent: "follow Θ", hidden: true, disabled: !h.control });
      follow.className = "follow";
      follow.dataset.region = region;
      follow.addEventListener("click", () => send({ type: "clear_region_rate", region }));
      label.htmlFor = input.id = "rate-" + region;
      input.addEventListener("input", () => {
        value.textContent = Number(input.value).toFixed(2);
        send({ type: "set_region_rate", region, value: Number(input.value) });
      });
      regionControls.set(region, { value, follow });
      regionsBox.appendChild(label);
      regionsBox.appendChild(follow);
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
      const controls = regionControls.get(input.dataset.region);
      controls.value.textContent = Number(shown).toFixed(2);
      controls.follow.hidden = theta === undefined;
    }
    if (state.capturing_neutral) message.textContent = "capturing neutral: " + state.capturing_neutral + " frames left";
  }

  // The worker's counts: frames received, the numbers missing from the stream; with its stats, rates and latency
  // over the last second (measured where the frames arrive).
  function onCounts(counts) {
    preview.framesReceived = counts.received;
    preview.lastReceivedFrame = counts.last;
    preview.gaps = counts.gaps;
    for (const n of counts.missed) if (preview.missedFrames.length < MISSED_KEPT) preview.missedFrames.push(n);
    if (counts.fps === undefined) return;
    preview.stats.fps = counts.fps;
    preview.stats.daemonMs = counts.daemonMs;
    preview.stats.transportMs = counts.transportMs;
  }

  function onFrame(f, counts) {
    onCounts(counts);
    preview.lastFrame = f;
    latest = f;
    feedFaces();
  }

  function connect() {
    // The page's own query carries the control token (printed by the daemon when it listens beyond loopback) and
    // the performer to show; both go on to the stream.
    const query = new URLSearchParams(location.search);
    const params = new URLSearchParams();
    if (query.get("token")) params.set("token", query.get("token"));
    if (query.get("performer")) params.set("performer", query.get("performer"));
    const suffix = params.toString() ? "?" + params.toString() : "";
    stream.onmessage = (event) => {
      const m = event.data;
      if (m.type === "frame") onFrame(m.frame, m.counts);
      else if (m.type === "stats") onCounts(m.stats);
      else if (m.type === "open") preview.connected = true;
      else if (m.type === "closed") {
        preview.connected = false;
        for (const el of [rateInput, neutralButton, neutralFrames]) el.disabled = true;
      }
      else if (m.type === "hello") onHello(m);
      else if (m.type === "basis") onBasis(m);
      else if (m.type === "warp") onWarp(m);
      else if (m.type === "state") onState(m.state);
      else if (m.type === "status") {
        preview.daemonDropped = m.dropped;
        preview.rejected = Object.values(m.status.rejected || {}).reduce((a, b) => a + b, 0);
        // An output the daemon cannot send to now (a name that does not resolve, no route): said on the page, so
        // whoever watches it sees why an engine gets nothing.
        preview.outputProblems = (m.status.outputs || []).filter((o) => o.problem).map((o) => o.problem);
      } else if (m.type === "error") { message.textContent = m.problem; preview.lastError = m.problem; }
      else if (m.type === "unreadable") { preview.lastError = "unreadable message: " + m.problem; }
      else if (m.type === "ack" && m.request && m.request.type === "capture_neutral") {
        message.textContent = "neutral capture started";
      }
    };
    const scheme = location.protocol === "https:" ? "wss://" : "ws://";
    stream.postMessage({ type: "connect", address: scheme + location.host + "/stream" + suffix });
  }

  rateInput.addEventListener("input", () => {
    rateValue.textContent = Number(rateInput.value).toFixed(2);
    send({ type: "set_rate", value: Number(rateInput.value) });
  });
  neutralButton.addEventListener("click", () => {
    send({ type: "capture_neutral", frames: Math.max(1, Math.round(Number(neutralFrames.value) || 30)) });
  });

  // Faces the hold keeps from tearing now (more than half a millimetre): the picture is not all the markers say.
  function held() {
    const faces = preview.views.filter((v) => v.visible && v.heldMm > 0.5);
    return faces.length ? "\nheld back (torn skin): " + faces.map((v) => `${v.name} ${v.heldMm.toFixed(1)} mm`).join(", ") : "";
  }

  // The page says when it draws the lighter mesh: the faces are not drawn with all the rig's triangles.
  function lighter() {
    const t = preview.renderer.triangles;
    return t && t.drawn < t.full ? `\nmesh: ${t.drawn.toLocaleString("en")} of ${t.full.toLocaleString("en")} ` +
      "triangles drawn (software WebGL; ?mesh=full for all)" : "";
  }

  // At most two, then how many more: the HUD must not grow over the face with a dozen outputs down.
  function outputProblems() {
    const all = preview.outputProblems;
    if (!all.length) return "";
    const shown = all.slice(0, 2).join("\n");
    return "\n" + shown + (all.length > 2 ? `\n…and ${all.length - 2} more outputs that cannot send` : "");
  }

  setInterval(() => {
    const s = preview.stats;
    const f = preview.lastFrame;
    hud.textContent = !preview.connected ? "connecting…" :
      `frame ${f ? f.n : "–"}   ${s.fps} fps in, ${s.drawFps || 0} drawn\n` +
      `latency: daemon ${s.daemonMs === null ? "–" : s.daemonMs.toFixed(2)} ms, ` +
      `to page ${s.transportMs === null ? "–" : s.transportMs.toFixed(1)} ms\n` +
      `drops: ${preview.gaps} missed, ${preview.daemonDropped} queue, ${preview.rejected} rejected input` +
      held() + lighter() +
      outputProblems() +
      (preview.lastError ? "\n" + preview.lastError : "");
  }, 250);

  connect();
})();
