// The page's copy of streamer.core.meshcheck.MeshChecker.hold_intact (read its docstring): where a face would
// tear (a triangle folded over, an edge stretched or crushed past the bound, a lid point inside its eyeball), each
// vertex keeps only the fraction t of its displacement from rest at which every element is intact, recovering
// along each edge by at most the strain `fade` away from there. The same steps and constants as the Python, so the
// page's faces are the offline pictures' faces.
"use strict";

// spec: the hello's mesh.skin_hold (streamer/formats/wire.py); rest: the rest vertices (V*3).
function makeSkinHold(spec, rest) {
  const n = rest.length / 3;
  const tris = Uint32Array.from(spec.triangles), edges = Uint32Array.from(spec.edges);
  const nt = tris.length / 3, ne = edges.length / 2;
  const restNormals = new Float64Array(3 * nt), restLengths = new Float64Array(ne);
  const cross = (p, a, b, c, out, o) => {
    const ux = p[3 * b] - p[3 * a], uy = p[3 * b + 1] - p[3 * a + 1], uz = p[3 * b + 2] - p[3 * a + 2];
    const vx = p[3 * c] - p[3 * a], vy = p[3 * c + 1] - p[3 * a + 1], vz = p[3 * c + 2] - p[3 * a + 2];
    out[o] = uy * vz - uz * vy; out[o + 1] = uz * vx - ux * vz; out[o + 2] = ux * vy - uy * vx;
  };
  for (let i = 0; i < nt; i++) {
    cross(rest, tris[3 * i], tris[3 * i + 1], tris[3 * i + 2], restNormals, 3 * i);
    const l = Math.hypot(restNormals[3 * i], restNormals[3 * i + 1], restNormals[3 * i + 2]);
    for (let d = 0; d < 3; d++) restNormals[3 * i + d] /= l;
  }
  const dist = (p, a, b) => Math.hypot(p[3 * a] - p[3 * b], p[3 * a + 1] - p[3 * b + 1], p[3 * a + 2] - p[3 * b + 2]);
  for (let e = 0; e < ne; e++) restLengths[e] = dist(rest, edges[2 * e], edges[2 * e + 1]);
  // Each vertex's edges, for the fade's shortest paths.
  const degree = new Uint32Array(n + 1);
  for (let e = 0; e < ne; e++) { degree[edges[2 * e] + 1]++; degree[edges[2 * e + 1] + 1]++; }
  for (let v = 0; v < n; v++) degree[v + 1] += degree[v];
  const fill = degree.slice(0, n), nbr = new Uint32Array(2 * ne), nbrEdge = new Uint32Array(2 * ne);
  for (let e = 0; e < ne; e++) {
    const a = edges[2 * e], b = edges[2 * e + 1];
    nbr[fill[a]] = b; nbrEdge[fill[a]++] = e; nbr[fill[b]] = a; nbrEdge[fill[b]++] = e;
  }
  const lids = spec.lid_points.map((g) => ({ centre: g.centre, size: g.size, elements: Uint32Array.from(g.elements),
                                             floor: Float64Array.from(g.floor) }));
  const cosLimit = spec.flip_cos, stretch = spec.stretch;

  // Element tests on positions p (a V*3 array): true where still torn. Each first compares squares (no square root,
  // no Math.hypot, which costs several times a multiply-add), and only an element within a relative 1e-9 of its
  // bound takes the exact test, the Python's formula: the same decisions as the Python's, for a fraction of the time.
  const NEAR = 1e-9;
  const cos2 = cosLimit * cosLimit;
  const lengthLow = new Float64Array(ne), lengthHigh = new Float64Array(ne);   // squared lengths surely intact
  for (let e = 0; e < ne; e++) {
    lengthHigh[e] = (stretch * restLengths[e]) ** 2 * (1 - NEAR);
    lengthLow[e] = (restLengths[e] / stretch) ** 2 * (1 + NEAR);
  }
  const flipped = (p, i) => {
    const a = 3 * tris[3 * i], b = 3 * tris[3 * i + 1], c = 3 * tris[3 * i + 2];
    const ux = p[b] - p[a], uy = p[b + 1] - p[a + 1], uz = p[b + 2] - p[a + 2];
    const vx = p[c] - p[a], vy = p[c + 1] - p[a + 1], vz = p[c + 2] - p[a + 2];
    const nx = uy * vz - uz * vy, ny = uz * vx - ux * vz, nz = ux * vy - uy * vx;
    const dot = nx * restNormals[3 * i] + ny * restNormals[3 * i + 1] + nz * restNormals[3 * i + 2];
    const l2 = nx * nx + ny * ny + nz * nz;
    if (cosLimit > 0 && l2 > 0) {                       // cos < limit: dot <= 0, or dot^2 < limit^2 |n|^2
      if (dot <= 0) return true;
      const margin = dot * dot - cos2 * l2;
      if (Math.abs(margin) > NEAR * cos2 * l2) return margin < 0;
    }
    const l = Math.hypot(nx, ny, nz);
    if (l === 0) return true;
    return dot / l < cosLimit;
  };
  const stretched = (p, e) => {
    const a = 3 * edges[2 * e], b = 3 * edges[2 * e + 1];
    const x = p[a] - p[b], y = p[a + 1] - p[b + 1], z = p[a + 2] - p[b + 2];
    const l2 = x * x + y * y + z * z;
    if (l2 > lengthLow[e] && l2 < lengthHigh[e]) return false;
    const l = Math.hypot(x, y, z), r = restLengths[e];
    return Math.max(l / r, r / Math.max(l, 1e-300)) > stretch;
  };
  const inside = (p, g, i) => {
    let x = 0, y = 0, z = 0;
    for (let j = 0; j < g.size; j++) {
      const v = 3 * g.elements[g.size * i + j];
      x += p[v]; y += p[v + 1]; z += p[v + 2];
    }
    x = x / g.size - g.centre[0]; y = y / g.size - g.centre[1]; z = z / g.size - g.centre[2];
    const f = g.floor[i];
    if (x * x + y * y + z * z > f * f * (1 + NEAR)) return false;
    return Math.hypot(x, y, z) < f;
  };

  const v = new Float64Array(3 * n), d = new Float64Array(3 * n), w = new Float64Array(3 * n);
  const t = new Float64Array(n), scale = new Float64Array(n), before = new Float64Array(n);

  // Every element (triangles, then edges, then lid points) by one id; each vertex's elements, so that a round after
  // the first tests only the elements whose vertices moved (the others keep their state: the same result, sooner).
  const lidGroup = [], lidIndex = [];
  lids.forEach((g, k) => { for (let i = 0; i < g.floor.length; i++) { lidGroup.push(k); lidIndex.push(i); } });
  const nl = lidGroup.length, total = nt + ne + nl;
  const verticesOf = (id) => {
    if (id < nt) return [tris[3 * id], tris[3 * id + 1], tris[3 * id + 2]];
    if (id < nt + ne) return [edges[2 * (id - nt)], edges[2 * (id - nt) + 1]];
    const g = lids[lidGroup[id - nt - ne]], i = lidIndex[id - nt - ne];
    return Array.from(g.elements.subarray(g.size * i, g.size * (i + 1)));
  };
  const torn = (p, id) => id < nt ? flipped(p, id) : id < nt + ne ? stretched(p, id - nt)
    : inside(p, lids[lidGroup[id - nt - ne]], lidIndex[id - nt - ne]);
  const incStart = new Uint32Array(n + 1);
  for (let id = 0; id < total; id++) for (const u of verticesOf(id)) incStart[u + 1]++;
  for (let u = 0; u < n; u++) incStart[u + 1] += incStart[u];
  const incFill = incStart.slice(0, n), incident = new Uint32Array(incStart[n]);
  for (let id = 0; id < total; id++) for (const u of verticesOf(id)) incident[incFill[u]++] = id;
  const seen = new Uint32Array(total);
  let stamp = 0;

  // The faulty elements' ids: of every element, or of those touching a vertex in `moved`.
  function faulty(p, moved) {
    const out = [];
    if (!moved) {
      for (let id = 0; id < total; id++) if (torn(p, id)) out.push(id);
      return out;
    }
    stamp++;
    for (const u of moved) {
      for (let k = incStart[u]; k < incStart[u + 1]; k++) {
        const id = incident[k];
        if (seen[id] === stamp) continue;
        seen[id] = stamp;
        if (torn(p, id)) out.push(id);
      }
    }
    return out;
  }

  // t lowered so that it recovers along each edge by at most fade * rest length / larger displacement of its ends:
  // shortest paths from the held vertices (a binary heap in typed arrays, lazy deletion: one entry per relaxation).
  const best = new Float64Array(n), step = new Float64Array(ne), reach = new Float64Array(n);
  const heapKey = new Float64Array(2 * ne + n), heapId = new Int32Array(2 * ne + n);
  let heapSize = 0;
  function push(key, u) {
    let i = heapSize++;
    while (i > 0) {
      const up = (i - 1) >> 1;
      if (heapKey[up] <= key) break;
      heapKey[i] = heapKey[up]; heapId[i] = heapId[up]; i = up;
    }
    heapKey[i] = key; heapId[i] = u;
  }
  function popInto(top) {          // top[0] = key, top[1] = id of the smallest entry, removed
    top[0] = heapKey[0]; top[1] = heapId[0];
    const key = heapKey[--heapSize], id = heapId[heapSize];
    let i = 0;
    for (;;) {
      const l = 2 * i + 1;
      if (l >= heapSize) break;
      const m = l + 1 < heapSize && heapKey[l + 1] < heapKey[l] ? l + 1 : l;
      if (heapKey[m] >= key) break;
      heapKey[i] = heapKey[m]; heapId[i] = heapId[m]; i = m;
    }
    heapKey[i] = key; heapId[i] = id;
  }
  const top = [0, 0];
  function fadeOut() {
    heapSize = 0;
    for (let u = 0; u < n; u++) {
      best[u] = t[u] < 1 ? t[u] : Infinity;
      if (best[u] < 1) push(best[u], u);
    }
    while (heapSize) {
      popInto(top);
      const key = top[0], u = top[1];
      if (key > best[u]) continue;
      for (let k = degree[u]; k < degree[u + 1]; k++) {
        const x = nbr[k], next = key + step[nbrEdge[k]];
        if (next < best[x] && next < 1) { best[x] = next; push(next, x); }
      }
    }
    for (let u = 0; u < n; u++) if (best[u] < t[u]) t[u] = best[u];
  }

  // out (V*3, the view's vertices after the lid guard) held intact, in place; returns the largest distance it
  // moved a vertex (0: the face was intact).
  function apply(out) {
    for (let i = 0; i < 3 * n; i++) { v[i] = out[i]; d[i] = out[i] - rest[i]; }
    t.fill(1);
    let first = true, moved = null;
    for (let round = 0; round <= spec.rounds + n; round++) {
      const bad = faulty(v, moved);
      if (!bad.length) break;
      if (first) {                 // held somewhere: the fade's steps, once (the displacements do not change)
        first = false;
        for (let u = 0; u < n; u++) reach[u] = Math.sqrt(d[3 * u] ** 2 + d[3 * u + 1] ** 2 + d[3 * u + 2] ** 2);
        for (let e = 0; e < ne; e++) {
          step[e] = spec.fade * restLengths[e] / Math.max(Math.max(reach[edges[2 * e]], reach[edges[2 * e + 1]]), 1e-12);
        }
      }
      scale.fill(1);
      for (const id of bad) {
        const ids = verticesOf(id);
        if (round >= spec.rounds) { for (const u of ids) scale[u] = 0; continue; }     // still torn: at rest
        // The intact fraction nearest to 1 first, down the grid 1 - 2^-k (meshcheck._nearest_intact_bracket: a
        // fault need not be monotone along the path, and bisecting from 0.5 would jump between its intervals on a
        // micrometre of input), then bisection between it and the grid point above.
        let low = 0, high = 0.5;
        for (let k = spec.bisections; k >= 1; k--) {
          const f = 1 - 2 ** -k;
          for (const u of ids) for (let c = 0; c < 3; c++) w[3 * u + c] = rest[3 * u + c] + f * t[u] * d[3 * u + c];
          if (!torn(w, id)) { low = f; high = k === spec.bisections ? 1 : 1 - 2 ** -(k + 1); break; }
        }
        for (let s = 0; s < spec.bisections; s++) {
          const mid = 0.5 * (low + high);
          // Only the element's own vertices move: each element scaled by its own fraction.
          for (const u of ids) for (let c = 0; c < 3; c++) w[3 * u + c] = rest[3 * u + c] + mid * t[u] * d[3 * u + c];
          if (torn(w, id)) high = mid; else low = mid;
        }
        for (const u of ids) if (low < scale[u]) scale[u] = low;
      }
      before.set(t);
      for (let u = 0; u < n; u++) t[u] *= scale[u];
      fadeOut();
      moved = [];
      for (let u = 0; u < n; u++) {
        if (t[u] === before[u]) continue;
        moved.push(u);
        for (let c = 0; c < 3; c++) v[3 * u + c] = rest[3 * u + c] + t[u] * d[3 * u + c];
      }
    }
    let largest = 0;      // how far it moved a vertex (what the page reports as held back)
    for (let u = 0; u < n; u++) {
      if (t[u] === 1) continue;
      largest = Math.max(largest, Math.hypot(v[3 * u] - out[3 * u], v[3 * u + 1] - out[3 * u + 1], v[3 * u + 2] - out[3 * u + 2]));
    }
    for (let i = 0; i < 3 * n; i++) out[i] = v[i];
    return largest;
  }

  return { apply };
}
