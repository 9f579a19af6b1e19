// streamer preview page: the faces' shapes, a Worker of the page (preview.js). For each frame the page hands it, it
// carries the markers into the rig's frame, warps the mesh through them (the marker views), deforms it by the
// contractions (the muscle view), keeps the lids on the eyeballs and the skin intact (hold.js), and computes the
// normals and the region gains; the finished position and normal arrays go back to the page as transferables
// (moved, not copied), and the page hands them back once it has drawn the next ones, so that after the first few
// frames nothing is allocated per frame. The page only uploads and draws: the shapes of frame n + 1 are made here
// while the page's thread draws frame n. The page sends a frame only when this worker is idle, always the newest
// it has received, so it never works through a backlog. The math is streamer.core.warp, streamer.core.muscles'
// deform, streamer.core.warp.EyeGuard and streamer.core.meshcheck's hold, step for step; the messages' layout is
// documented in streamer/formats/wire.py.
"use strict";

importScripts("hold.js", "lighter.js");

// Messages from the page:
//   {type: "mesh", generation, mesh: the hello's mesh or null, markers: the hello's marker names, regions,
//    views: [{name, drive: "markers" | "muscles", source: "orig" | "exag"}], lighter: the share of the triangles
//    to draw (lighter.js), or null for all}
//   {type: "basis" | "warp", generation, ...}: the hello's bulk messages, as the stream's worker typed them
//   {type: "frame", generation, frame, views: [the names of the views shown]}
//   {type: "spare", arrays: [Float32Array]}: arrays of an earlier answer, handed back for reuse
// and the answer to each frame:
//   {type: "faces", generation, n, views: [{name, vertices, normals, heldMm}], orig, exag (the markers in the rig's
//    frame, K*3, NaN where missing), gains: {region: gain | null}, motion, ms, phases}, or, where shaping the
//    frame failed, {type: "faces", generation, error, views: []}
// and, once after a mesh asked for it, {type: "lighter", generation, triangles: Uint32Array, ms}.
let mesh = null, generation = -1, markerNames = [], regions = {};
const views = {};          // name -> {drive, source, held, everSeen}
const spare = [];          // Float32Arrays of 3V the page handed back

onmessage = (event) => {
  const m = event.data;
  if (m.type === "spare") { for (const a of m.arrays) if (mesh && a.length === mesh.rest.length) spare.push(a); return; }
  if (m.type === "mesh") { setup(m); return; }
  if (m.generation !== generation) return;                     // for a mesh since replaced
  if (m.type === "basis") onBasis(m);
  else if (m.type === "warp") onWarp(m);
  else if (m.type === "frame") {
    // A frame always gets an answer: the page hands over the next frame only once this one is answered, so a
    // frame that failed unanswered would freeze the faces until the page is reloaded. The error is the page's
    // too (raised again here, it reaches the page's onerror).
    try {
      postFaces(m.frame, m.views);
    } catch (error) {
      postMessage({ type: "faces", generation, error: String(error), views: [] });
      setTimeout(() => { throw error; });
    }
  }
};

// ------------------------------------------------------------------------------------------------ maths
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

// ------------------------------------------------------------------------------------------------ the mesh
function setup(m) {
  generation = m.generation;
  markerNames = m.markers || [];
  regions = m.regions || {};
  spare.length = 0;
  for (const name of Object.keys(views)) delete views[name];
  mesh = null;                                // not the last mesh's, should this one fail to build
  mesh = m.mesh ? makeMesh(m.mesh) : null;
  for (const v of m.views) {
    views[v.name] = { drive: v.drive, source: v.source,
                      held: mesh && mesh.warp ? new Float32Array(3 * mesh.warp.k) : null,   // a marker's last seen place
                      everSeen: mesh && mesh.warp ? new Uint8Array(mesh.warp.k) : null };
  }
  if (m.mesh && m.lighter) {
    const start = performance.now();
    const triangles = lighterTriangles(mesh.rest, m.mesh.triangles, m.mesh.colors ? new Float32Array(m.mesh.colors) : null,
                                       lockedVertices(m.mesh), m.lighter);
    postMessage({ type: "lighter", generation, triangles, ms: performance.now() - start }, [triangles.buffer]);
  }
}

// The vertices the lighter mesh keeps where they are: each warp marker's three support vertices (the markers sit
// on the drawn skin as on the full one) and the lids the guard keeps off the eyeballs (a lid drawn coarser would
// cut into its ball). lighter.js keeps the outline and the openings itself.
function lockedVertices(m) {
  const locked = new Uint8Array(m.vertices.length / 3);
  if (m.warp) {
    for (const v of m.warp.support) locked[v] = 1;
    for (const v of m.warp.eye_guard.lids) locked[v] = 1;
    for (const v of m.warp.eye_guard.upper || []) locked[v] = 1;
  }
  return locked;
}

function makeMesh(m) {
  const rest = new Float32Array(m.vertices);
  const out = {
    rest, toMesh: m.to_mesh, registration: m.registration || null,
    // filled by the "basis" messages that follow the hello, one per channel (until then a channel moves nothing)
    basis: Array.from({ length: m.basis_channels || 0 }, () => ({ index: new Uint32Array(0), delta: new Float32Array(0) })),
    jaw: m.jaw || null, triangles: Uint32Array.from(m.triangles), warp: null, guard: null,
    hold: m.skin_hold ? makeSkinHold(m.skin_hold, rest) : null,
  };
  if (out.jaw) out.jaw.weights = new Float32Array(out.jaw.weights);
  if (m.warp) {
    const k = m.warp.markers.length;
    // W by columns, as it arrives (one sparse column per marker): a frame's product costs its non-zeros.
    out.warp = { markers: Int32Array.from(m.warp.markers), support: Uint32Array.from(m.warp.support),
                 blend: new Float32Array(m.warp.blend), k, restPoints: new Float32Array(3 * k),
                 columns: Array.from({ length: k }, () => ({ index: new Uint32Array(0), weight: new Float32Array(0) })),
                 displacement: new Float64Array(3 * k), seen: new Uint8Array(k), turnedPoints: new Float32Array(3 * k),
                 column: {} };           // hello marker index -> warp column
    m.warp.markers.forEach((marker, j) => { out.warp.column[marker] = j; });
    const g = m.warp.eye_guard;
    out.guard = { lids: Uint32Array.from(g.lids), eye: Uint32Array.from(g.eye), centres: g.centres,
                  rest: new Float32Array(g.rest), hold: new Float32Array(g.hold), floors: new Float32Array(g.floors),
                  upper: Uint32Array.from(g.upper || []), upperEye: Uint32Array.from(g.upper_eye || []),
                  upperFloor: Float64Array.from(g.upper_floor || []), soft: g.soft || 0.05 };
    blendPoints(out.warp, rest, out.warp.restPoints);
  }
  return out;
}

function onBasis(b) {
  // One channel's displacement per unit contraction (sparse), sent after the hello.
  if (!mesh || !(b.channel >= 0 && b.channel < mesh.basis.length)) return;
  mesh.basis[b.channel] = { index: typed(Uint32Array, b.index), delta: typed(Float32Array, b.delta) };
}

function onWarp(m) {
  // Column m.marker of the marker view's W (sparse), sent after the basis.
  if (!mesh || !mesh.warp || !(m.marker >= 0 && m.marker < mesh.warp.k)) return;
  mesh.warp.columns[m.marker] = { index: typed(Uint32Array, m.index), weight: typed(Float32Array, m.weight) };
}

// The stream's worker types the bulk arrays (and the page hands their buffers on); anything else is copied into one.
function typed(Type, values) { return values instanceof Type ? values : Type.from(values); }

// ------------------------------------------------------------------------------------------------ shapes
// The warp markers' points on a mesh (each the blend of its three support vertices).
function blendPoints(w, vertices, out) {
  for (let k = 0; k < w.k; k++) {
    let x = 0, y = 0, z = 0;
    for (let j = 0; j < 3; j++) {
      const v = 3 * w.support[3 * k + j], b = w.blend[3 * k + j];
      x += b * vertices[v]; y += b * vertices[v + 1]; z += b * vertices[v + 2];
    }
    out[3 * k] = x; out[3 * k + 1] = y; out[3 * k + 2] = z;
  }
}

// Vertex v of src turned about the jaw's hinge by angle th into out (Rodrigues).
function turn(src, out, v, th) {
  const a = mesh.jaw.axis, p = mesh.jaw.pivot;
  const x = src[3 * v] - p[0], y = src[3 * v + 1] - p[1], z = src[3 * v + 2] - p[2];
  const cs = Math.cos(th), sn = Math.sin(th), dot = (a[0] * x + a[1] * y + a[2] * z) * (1 - cs);
  out[3 * v] = p[0] + x * cs + (a[1] * z - a[2] * y) * sn + a[0] * dot;
  out[3 * v + 1] = p[1] + y * cs + (a[2] * x - a[0] * z) * sn + a[1] * dot;
  out[3 * v + 2] = p[2] + z * cs + (a[0] * y - a[1] * x) * sn + a[2] * dot;
}

// The muscle view: the rest mesh plus each channel's basis times its contraction, the jaw turned, the lid guard, the
// hold; how much the hold held back.
function deform(c, out) {
  const rest = mesh.rest, n = rest.length;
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
    const w = jaw.weights, angle = c[jaw.channel];
    for (let v = 0; v < n / 3; v++) if (w[v]) turn(out, out, v, w[v] * angle);
  }
  guard(out);
  return mesh.hold ? mesh.hold.apply(out) : 0;      // hold.js: no torn skin, as offline; how much it held back
}

// The jaw's angle that best explains the warp markers' points (least squares, Gauss-Newton from the rest, inside
// the rig's jaw range), as streamer.core.warp.MarkerWarp.jaw_angle.
const tv = new Float32Array(3);
function jawAngle(points, seen) {
  const jaw = mesh.jaw, w = mesh.warp;
  if (!jaw || !jaw.range) return 0;
  const weights = jaw.weights, a = jaw.axis, p = jaw.pivot;
  let any = false;
  for (let k = 0; k < w.k; k++) if (seen[k]) for (let j = 0; j < 3; j++) if (weights[w.support[3 * k + j]] > 0) any = true;
  if (!any) return 0;
  let angle = 0;
  for (let it = 0; it < 6; it++) {
    let num = 0, den = 0;
    for (let k = 0; k < w.k; k++) {
      if (!seen[k]) continue;
      let px = 0, py = 0, pz = 0, tx = 0, ty = 0, tz = 0;
      for (let j = 0; j < 3; j++) {
        const v = w.support[3 * k + j], b = w.blend[3 * k + j], wt = weights[v];
        const x = mesh.rest[3 * v] - p[0], y = mesh.rest[3 * v + 1] - p[1], z = mesh.rest[3 * v + 2] - p[2];
        const th = wt * angle, cs = Math.cos(th), sn = Math.sin(th), dot = (a[0] * x + a[1] * y + a[2] * z) * (1 - cs);
        tv[0] = x * cs + (a[1] * z - a[2] * y) * sn + a[0] * dot;
        tv[1] = y * cs + (a[2] * x - a[0] * z) * sn + a[1] * dot;
        tv[2] = z * cs + (a[0] * y - a[1] * x) * sn + a[2] * dot;
        px += b * (p[0] + tv[0]); py += b * (p[1] + tv[1]); pz += b * (p[2] + tv[2]);
        tx += b * wt * (a[1] * tv[2] - a[2] * tv[1]); ty += b * wt * (a[2] * tv[0] - a[0] * tv[2]);
        tz += b * wt * (a[0] * tv[1] - a[1] * tv[0]);
      }
      num += tx * (points[3 * k] - px) + ty * (points[3 * k + 1] - py) + tz * (points[3 * k + 2] - pz);
      den += tx * tx + ty * ty + tz * tz;
    }
    const step = num / Math.max(den, 1e-12);
    angle = Math.min(Math.max(angle + step, jaw.range[0]), jaw.range[1]);
    if (Math.abs(step) < 1e-9) break;
  }
  return angle;
}

// The marker view: the rest mesh turned by the jaw fitted to the markers, plus W times what the turn leaves of each
// marker's displacement, then the lid guard and the hold (streamer/core/warp.py). points: the frame's markers in the
// rig's frame (K*3 over the hello's markers, NaN where missing). A marker missing from this frame keeps its last seen
// place (the offline warp, which has no past, takes it as at rest).
function warp(points, view, out) {
  const w = mesh.warp, rest = mesh.rest, n = rest.length / 3, k = w.k;
  const seen = w.seen, target = view.held;
  seen.fill(0);
  for (let j = 0; j < k; j++) {
    const m = 3 * w.markers[j], x = points[m];
    if (!isFinite(x)) continue;
    seen[j] = 1; view.everSeen[j] = 1;
    target[3 * j] = x; target[3 * j + 1] = points[m + 1]; target[3 * j + 2] = points[m + 2];
  }
  const angle = jawAngle(target, seen);
  out.set(rest);
  if (angle && mesh.jaw) { const jw = mesh.jaw.weights; for (let v = 0; v < n; v++) if (jw[v]) turn(rest, out, v, jw[v] * angle); }
  const turnedPoints = w.turnedPoints;
  blendPoints(w, out, turnedPoints);
  // A marker never seen yet moves with the jaw's turn only (as streamer.core.warp does with a missing one).
  const d = w.displacement;
  d.fill(0);
  for (let j = 0; j < k; j++) if (view.everSeen[j]) for (let c = 0; c < 3; c++) d[3 * j + c] = target[3 * j + c] - turnedPoints[3 * j + c];
  // out += W d, column by column over each column's non-zeros (W is mostly zeros: a marker moves the skin within
  // 45 mm of it over the skin)
  for (let j = 0; j < k; j++) {
    const dx = d[3 * j], dy = d[3 * j + 1], dz = d[3 * j + 2];
    if (!dx && !dy && !dz) continue;
    const index = w.columns[j].index, weight = w.columns[j].weight;
    for (let i = 0; i < index.length; i++) {
      const v = 3 * index[i], s = weight[i];
      out[v] += s * dx; out[v + 1] += s * dy; out[v + 2] += s * dz;
    }
  }
  guard(out);
  return mesh.hold ? mesh.hold.apply(out) : 0;      // hold.js: no torn skin, as offline; how much it held back
}

// The lids kept on the eyeballs (streamer.core.warp.EyeGuard): the upper lid's elevation about its ball floored,
// softly, a little above the held lower rim's; then each lid vertex back toward its rest distance from the centre.
function guard(out) {
  const g = mesh.guard;
  if (!g) return;
  const s = g.soft;
  for (let i = 0; i < g.upper.length; i++) {
    const v = 3 * g.upper[i], c = 3 * g.upperEye[i];
    const y = out[v + 1] - g.centres[c + 1], z = out[v + 2] - g.centres[c + 2];
    const height = Math.atan2(y, z) - g.upperFloor[i];
    if (height >= s) continue;
    const turn = s * Math.exp(height / s - 1) - height, cs = Math.cos(turn), sn = Math.sin(turn);
    out[v + 1] = g.centres[c + 1] + z * sn + y * cs;
    out[v + 2] = g.centres[c + 2] + z * cs - y * sn;
  }
  for (let i = 0; i < g.lids.length; i++) {
    const v = 3 * g.lids[i], c = 3 * g.eye[i];
    const x = out[v] - g.centres[c], y = out[v + 1] - g.centres[c + 1], z = out[v + 2] - g.centres[c + 2];
    const dist = Math.max(Math.hypot(x, y, z), 1e-12);
    const wanted = Math.max(g.hold[i] * g.rest[i] + (1 - g.hold[i]) * dist, g.floors[i]);
    const f = wanted / dist;
    out[v] = g.centres[c] + x * f; out[v + 1] = g.centres[c + 1] + y * f; out[v + 2] = g.centres[c + 2] + z * f;
  }
}

// Vertex normals, area-weighted over the triangles round each vertex (the shader normalises them).
function computeNormals(out, nr) {
  const t = mesh.triangles;
  nr.fill(0);
  for (let f = 0; f < t.length; f += 3) {
    const i = 3 * t[f], j = 3 * t[f + 1], k = 3 * t[f + 2];
    const ux = out[j] - out[i], uy = out[j + 1] - out[i + 1], uz = out[j + 2] - out[i + 2];
    const vx = out[k] - out[i], vy = out[k + 1] - out[i + 1], vz = out[k + 2] - out[i + 2];
    const nx = uy * vz - uz * vy, ny = uz * vx - ux * vz, nz = ux * vy - uy * vx;
    nr[i] += nx; nr[i + 1] += ny; nr[i + 2] += nz; nr[j] += nx; nr[j + 1] += ny; nr[j + 2] += nz;
    nr[k] += nx; nr[k + 1] += ny; nr[k + 2] += nz;
  }
}

// ------------------------------------------------------------------------------------------------ markers
// Head-frame marker i (an index into the hello's markers) into the rig's frame: as the solver carries it (rig point
// + J (m - neutral), streamer.core.registration), for the warp's markers; others by the similarity (to_mesh) alone.
function toRig(x, y, z, i) {
  const r = mesh.registration, w = mesh.warp;
  const j = w && r ? w.column[i] : undefined;
  if (j === undefined) return mesh.toMesh ? apply(mesh.toMesh, x, y, z) : [x, y, z];
  const J = r.jacobians, n = r.neutral, q = w.restPoints;
  const dx = x - n[3 * j], dy = y - n[3 * j + 1], dz = z - n[3 * j + 2];
  return [q[3 * j] + J[9 * j] * dx + J[9 * j + 1] * dy + J[9 * j + 2] * dz,
          q[3 * j + 1] + J[9 * j + 3] * dx + J[9 * j + 4] * dy + J[9 * j + 5] * dz,
          q[3 * j + 2] + J[9 * j + 6] * dx + J[9 * j + 7] * dy + J[9 * j + 8] * dz];
}

// Markers in the rig's frame (head frame, then the registration), K*3 with NaN where missing; without a mesh,
// capture space.
function markerPoints(values, head) {
  const out = new Float64Array(values.length).fill(NaN);
  const toHead = mesh && head ? invertRigid(head) : null;
  for (let i = 0; i + 2 < values.length; i += 3) {
    if (values[i] === null) continue;
    let p = [values[i], values[i + 1], values[i + 2]];
    if (toHead) p = apply(toHead, p[0], p[1], p[2]);
    if (mesh) p = toRig(p[0], p[1], p[2], i / 3);
    out[i] = p[0]; out[i + 1] = p[1]; out[i + 2] = p[2];
  }
  return out;
}

// How much each region is exaggerated now: the exaggerated markers' distance from the rest marker points over the
// input's, summed over the region's markers (rig frame); null ("still") below half a millimetre of input motion.
function regionGains(orig, exag) {
  const gains = {};
  if (!mesh || !mesh.warp) return gains;
  const w = mesh.warp, index = {};
  for (let j = 0; j < w.k; j++) index[markerNames[w.markers[j]]] = j;
  for (const [region, names] of Object.entries(regions)) {
    let din = 0, dout = 0;
    for (const name of names) {
      const j = index[name];
      if (j === undefined) continue;
      const m = w.markers[j];
      if (!isFinite(orig[3 * m]) || !isFinite(exag[3 * m])) continue;
      din += Math.hypot(orig[3 * m] - w.restPoints[3 * j], orig[3 * m + 1] - w.restPoints[3 * j + 1],
                        orig[3 * m + 2] - w.restPoints[3 * j + 2]);
      dout += Math.hypot(exag[3 * m] - w.restPoints[3 * j], exag[3 * m + 1] - w.restPoints[3 * j + 1],
                         exag[3 * m + 2] - w.restPoints[3 * j + 2]);
    }
    gains[region] = din / Math.max(1, names.length) < 0.5 ? null : dout / din;
  }
  return gains;
}

// ------------------------------------------------------------------------------------------------ a frame
function array() { return spare.pop() || new Float32Array(mesh.rest.length); }

// The time of each step (ms, summed over the faces).
let lapStart = 0, laps = {};
function lap(name) {
  const now = performance.now();
  laps[name] = (laps[name] || 0) + now - lapStart;
  lapStart = now;
}

function postFaces(frame, shownNames) {
  const start = lapStart = performance.now();
  laps = {};
  const orig = markerPoints(frame.orig, frame.head), exag = markerPoints(frame.exag, frame.head);
  lap("markers");
  const done = [], transfer = [];
  let motion = null;
  if (mesh) {
    for (const name of shownNames) {
      const v = views[name];
      if (!v || (v.drive === "markers" && !mesh.warp) || (v.drive === "muscles" && !frame.c)) continue;
      const vertices = array(), normals = array();
      let heldMm;
      if (v.drive === "markers") { heldMm = warp(v.source === "orig" ? orig : exag, v, vertices); lap("warp"); }
      else { heldMm = deform(frame.c, vertices); lap("deform"); }
      computeNormals(vertices, normals);
      lap("normals");
      done.push({ name, vertices, normals, heldMm });
      transfer.push(vertices.buffer, normals.buffer);
    }
    // the mean vertex displacement of the exaggerated face shown (the first face, if none is)
    const moving = done.find((d) => views[d.name].source === "exag") || done[0];
    if (moving) {
      const out = moving.vertices, rest = mesh.rest;
      let sum = 0;
      for (let i = 0; i < rest.length; i++) sum += Math.abs(out[i] - rest[i]);
      motion = sum / (rest.length / 3);
    }
  }
  const gains = regionGains(orig, exag);
  lap("gains");
  postMessage({ type: "faces", generation, n: frame.n, views: done, orig, exag, gains, motion,
                ms: performance.now() - start, phases: laps }, transfer);
}
