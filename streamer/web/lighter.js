// streamer preview page: a lighter triangle list for software rasterisers (SwiftShader, llvmpipe), made once from
// the rig's rest mesh in the faces' worker (face.js). A software rasteriser spends about a microsecond a triangle
// (the rig's three faces: 28,812 triangles, most of a frame's time), whatever their pixels; the faces' triangles
// are a few pixels each at the page's size, so fewer of them look the same. Only the triangles change: every
// vertex is still shaped every frame (positions and normals from the full mesh), and the lighter list is made of
// the same vertices, a subset of them, so the markers' support vertices and the lids (locked: see lockedVertices
// in face.js) and the mask's outline and the openings of the eyes and mouth (boundary vertices, which never move
// here) stay exactly where the full mesh has them.
//
// The method: half-edge collapses (a vertex merged into a neighbour, which keeps its place), cheapest first by the
// quadric error of the planes of the triangles round both (Garland and Heckbert), refused where the collapse
// would fold a triangle (its normal turned by more than 30 degrees, or facing away from the full mesh's normal at
// any of its corners), make a sliver, stretch an edge past three
// times the local mean edge length, break the surface's topology (the link condition), or merge two colours (the
// eyes' iris and pupil keep their rims).
"use strict";

// positions: V*3 rest positions; triangles: T*3 vertex indices; colors: V*3 or null; locked: Uint8Array(V), 1 for
// vertices that must stay; keep: the share of the triangles to keep (0 to 1). Returns a Uint32Array of triangles
// over the same vertices.
function lighterTriangles(positions, triangles, colors, locked, keep) {
  const n = positions.length / 3, m = triangles.length / 3;
  const tri = Int32Array.from(triangles), alive = new Uint8Array(m).fill(1);
  let aliveCount = m;
  const target = Math.max(1, Math.round(keep * m));
  const around = Array.from({ length: n }, () => []);          // each vertex's triangles (alive or not: checked)
  for (let t = 0; t < m; t++) for (let j = 0; j < 3; j++) around[tri[3 * t + j]].push(t);
  const P = (v, c) => positions[3 * v + c];

  // Boundary vertices (an edge with one triangle): they never move.
  const edgeCount = new Map();
  const key = (a, b) => a < b ? a * n + b : b * n + a;
  for (let t = 0; t < m; t++) for (let j = 0; j < 3; j++) {
    const k = key(tri[3 * t + j], tri[3 * t + (j + 1) % 3]);
    edgeCount.set(k, (edgeCount.get(k) || 0) + 1);
  }
  const fixed = Uint8Array.from(locked);
  for (const [k, count] of edgeCount) if (count !== 2) { fixed[Math.floor(k / n)] = 1; fixed[k % n] = 1; }

  // Each vertex's quadric (the planes of its triangles, area-weighted) and its mean edge length.
  const Q = new Float64Array(10 * n), meanEdge = new Float64Array(n), edges = new Float64Array(n);
  for (let t = 0; t < m; t++) {
    const a = tri[3 * t], b = tri[3 * t + 1], c = tri[3 * t + 2];
    const ux = P(b, 0) - P(a, 0), uy = P(b, 1) - P(a, 1), uz = P(b, 2) - P(a, 2);
    const vx = P(c, 0) - P(a, 0), vy = P(c, 1) - P(a, 1), vz = P(c, 2) - P(a, 2);
    let nx = uy * vz - uz * vy, ny = uz * vx - ux * vz, nz = ux * vy - uy * vx;
    const l = Math.sqrt(nx * nx + ny * ny + nz * nz);
    if (l > 0) {
      const area = l / 2;
      nx /= l; ny /= l; nz /= l;
      const d = -(nx * P(a, 0) + ny * P(a, 1) + nz * P(a, 2));
      const q = [nx * nx, nx * ny, nx * nz, nx * d, ny * ny, ny * nz, ny * d, nz * nz, nz * d, d * d];
      for (const v of [a, b, c]) for (let i = 0; i < 10; i++) Q[10 * v + i] += area * q[i];
    }
    for (const [x, y] of [[a, b], [b, c], [c, a]]) {
      const e = Math.hypot(P(x, 0) - P(y, 0), P(x, 1) - P(y, 1), P(x, 2) - P(y, 2));
      meanEdge[x] += e; meanEdge[y] += e; edges[x]++; edges[y]++;
    }
  }
  for (let v = 0; v < n; v++) meanEdge[v] = edges[v] ? meanEdge[v] / edges[v] : 0;
  // The full mesh's vertex normals at rest (area-weighted): the page shades every vertex with the full mesh's
  // normal, so a lighter triangle must face the same side as the normals at its three corners, or it is drawn
  // lit from behind.
  const restNormal = new Float64Array(3 * n);
  for (let t = 0; t < m; t++) {
    const a = tri[3 * t], b = tri[3 * t + 1], c = tri[3 * t + 2];
    const ux = P(b, 0) - P(a, 0), uy = P(b, 1) - P(a, 1), uz = P(b, 2) - P(a, 2);
    const vx = P(c, 0) - P(a, 0), vy = P(c, 1) - P(a, 1), vz = P(c, 2) - P(a, 2);
    const nx = uy * vz - uz * vy, ny = uz * vx - ux * vz, nz = ux * vy - uy * vx;
    for (const v of [a, b, c]) { restNormal[3 * v] += nx; restNormal[3 * v + 1] += ny; restNormal[3 * v + 2] += nz; }
  }
  for (let v = 0; v < n; v++) {
    const l = Math.hypot(restNormal[3 * v], restNormal[3 * v + 1], restNormal[3 * v + 2]) || 1;
    for (let c = 0; c < 3; c++) restNormal[3 * v + c] /= l;
  }
  // after (a triangle's normal, length la) against the rest normals of its corners x, y, z: within about 78 degrees
  // of each (cos 0.2), a margin for the face's motion, which turns the corners' normals and the triangle alike.
  const FACING = 0.2;
  const faces = (x, y, z, la) => [x, y, z].every((w) =>
    after[0] * restNormal[3 * w] + after[1] * restNormal[3 * w + 1] + after[2] * restNormal[3 * w + 2] > FACING * la);
  const maxEdge = new Float64Array(n);
  for (let v = 0; v < n; v++) maxEdge[v] = 3 * meanEdge[v];

  const sameColor = (u, v) => !colors || (Math.abs(colors[3 * u] - colors[3 * v]) < 1e-6
    && Math.abs(colors[3 * u + 1] - colors[3 * v + 1]) < 1e-6 && Math.abs(colors[3 * u + 2] - colors[3 * v + 2]) < 1e-6);

  // The error of v's place under the quadrics of u and v.
  function cost(u, v) {
    const x = P(v, 0), y = P(v, 1), z = P(v, 2), a = 10 * u, b = 10 * v;
    const q = (i) => Q[a + i] + Q[b + i];
    return q(0) * x * x + 2 * q(1) * x * y + 2 * q(2) * x * z + 2 * q(3) * x + q(4) * y * y + 2 * q(5) * y * z
      + 2 * q(6) * y + q(7) * z * z + 2 * q(8) * z + q(9);
  }

  // A binary heap of [cost, u, v, version of u, version of v when pushed].
  const heap = [];
  const version = new Uint32Array(n), dead = new Uint8Array(n);
  function push(entry) {
    heap.push(entry);
    let i = heap.length - 1;
    while (i > 0) {
      const up = (i - 1) >> 1;
      if (heap[up][0] <= entry[0]) break;
      heap[i] = heap[up]; i = up;
    }
    heap[i] = entry;
  }
  function pop() {
    const top = heap[0], last = heap.pop();
    if (heap.length) {
      let i = 0;
      for (;;) {
        const l = 2 * i + 1;
        if (l >= heap.length) break;
        const c = l + 1 < heap.length && heap[l + 1][0] < heap[l][0] ? l + 1 : l;
        if (heap[c][0] >= last[0]) break;
        heap[i] = heap[c]; i = c;
      }
      heap[i] = last;
    }
    return top;
  }
  function neighbours(u) {
    const out = new Set();
    for (const t of around[u]) if (alive[t]) for (let j = 0; j < 3; j++) if (tri[3 * t + j] !== u) out.add(tri[3 * t + j]);
    return out;
  }
  function offer(u, v) {
    if (!fixed[u] && !dead[u] && !dead[v] && sameColor(u, v)) push([cost(u, v), u, v, version[u], version[v]]);
  }

  const normal = (a, b, c, px, py, pz, out) => {   // the normal of triangle a b c with a's place at p
    const ux = P(b, 0) - px, uy = P(b, 1) - py, uz = P(b, 2) - pz;
    const vx = P(c, 0) - px, vy = P(c, 1) - py, vz = P(c, 2) - pz;
    out[0] = uy * vz - uz * vy; out[1] = uz * vx - ux * vz; out[2] = ux * vy - uy * vx;
  };
  const before = new Float64Array(3), after = new Float64Array(3);
  const COS_TURN = Math.cos(30 * Math.PI / 180), QUALITY = 0.2;
  // Whether u may merge into v now: the link condition, and no triangle of u folded, thin or stretched.
  function allowed(u, v) {
    const nu = neighbours(u);
    if (!nu.has(v)) return false;
    const nv = neighbours(v);
    let shared = 0, common = 0;
    for (const t of around[u]) if (alive[t] && (tri[3 * t] === v || tri[3 * t + 1] === v || tri[3 * t + 2] === v)) shared++;
    for (const w of nu) if (nv.has(w)) common++;
    if (shared !== 2 || common !== 2) return false;
    for (const t of around[u]) {
      if (!alive[t]) continue;
      const a = tri[3 * t], b = tri[3 * t + 1], c = tri[3 * t + 2];
      if (a === v || b === v || c === v) continue;
      // rotate so that u comes first
      const [p, q] = a === u ? [b, c] : b === u ? [c, a] : [a, b];
      normal(u, p, q, P(u, 0), P(u, 1), P(u, 2), before);
      normal(v, p, q, P(v, 0), P(v, 1), P(v, 2), after);
      const lb = Math.hypot(before[0], before[1], before[2]), la = Math.hypot(after[0], after[1], after[2]);
      if (la === 0 || before[0] * after[0] + before[1] * after[1] + before[2] * after[2] < COS_TURN * la * lb) return false;
      if (!faces(v, p, q, la)) return false;
      const e1 = (P(p, 0) - P(v, 0)) ** 2 + (P(p, 1) - P(v, 1)) ** 2 + (P(p, 2) - P(v, 2)) ** 2;
      const e2 = (P(q, 0) - P(v, 0)) ** 2 + (P(q, 1) - P(v, 1)) ** 2 + (P(q, 2) - P(v, 2)) ** 2;
      const e3 = (P(p, 0) - P(q, 0)) ** 2 + (P(p, 1) - P(q, 1)) ** 2 + (P(p, 2) - P(q, 2)) ** 2;
      if (2 * Math.sqrt(3) * la < QUALITY * (e1 + e2 + e3)) return false;        // 4 sqrt(3) area / sum of squares
      const cap = Math.min(maxEdge[p], maxEdge[q], maxEdge[v]) ** 2;
      if (e1 > cap || e2 > cap) return false;
    }
    return true;
  }

  for (let u = 0; u < n; u++) for (const v of neighbours(u)) offer(u, v);
  while (aliveCount > target && heap.length) {
    const [, u, v, vu, vv] = pop();
    if (dead[u] || dead[v] || vu !== version[u] || vv !== version[v] || !allowed(u, v)) continue;
    // u merged into v: the two triangles on the edge go, u's others take v in its place
    for (const t of around[u]) {
      if (!alive[t]) continue;
      let hasV = false;
      for (let j = 0; j < 3; j++) if (tri[3 * t + j] === v) hasV = true;
      if (hasV) { alive[t] = 0; aliveCount--; continue; }
      for (let j = 0; j < 3; j++) if (tri[3 * t + j] === u) tri[3 * t + j] = v;
      around[v].push(t);
    }
    dead[u] = 1;
    for (let i = 0; i < 10; i++) Q[10 * v + i] += Q[10 * u + i];
    version[v]++;
    for (const w of neighbours(v)) { version[w]++; }
    for (const w of neighbours(v)) {
      offer(v, w);
      for (const x of neighbours(w)) { offer(w, x); offer(x, w); }
    }
  }
  const out = new Uint32Array(3 * aliveCount);
  let k = 0;
  for (let t = 0; t < m; t++) if (alive[t]) { out[k++] = tri[3 * t]; out[k++] = tri[3 * t + 1]; out[k++] = tri[3 * t + 2]; }
  return out;
}
