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

  // Element tests on positions p (a V*3 array): true where still torn.
  const normal = new Float64Array(3);
  const flipped = (p, i) => {
    cross(p, tris[3 * i], tris[3 * i + 1], tris[3 * i + 2], normal, 0);
    const l = Math.hypot(normal[0], normal[1], normal[2]);
    if (l === 0) return true;
    return (normal[0] * restNormals[3 * i] + normal[1] * restNormals[3 * i + 1] + normal[2] * restNormals[3 * i + 2]) / l
      < cosLimit;
  };
  const stretched = (p, e) => {
    const l = dist(p, edges[2 * e], edges[2 * e + 1]), r = restLengths[e];
    return Math.max(l / r, r / Math.max(l, 1e-300)) > stretch;
  };
  const inside = (p, g, i) => {
    let x = 0, y = 0, z = 0;
    for (let j = 0; j < g.size; j++) {
      const v = 3 * g.elements[g.size * i + j];
      x += p[v]; y += p[v + 1]; z += p[v + 2];
    }
    x = x / g.size - g.centre[0]; y = y / g.size - g.centre[1]; z = z / g.size - g.centre[2];
    return Math.hypot(x, y, z) < g.floor[i];
  };

  const v = new Float64Array(3 * n), d = new Float64Array(3 * n), w = new Float64Array(3 * n);
  const t = new Float64Array(n), scale = new Float64Array(n), best = new Float64Array(n);

  // Every faulty element as [vertex ids, test on positions].
  function faulty(p) {
    const out = [];
    for (let i = 0; i < nt; i++) if (flipped(p, i)) out.push([[tris[3 * i], tris[3 * i + 1], tris[3 * i + 2]], (q) => flipped(q, i)]);
    for (let e = 0; e < ne; e++) if (stretched(p, e)) out.push([[edges[2 * e], edges[2 * e + 1]], (q) => stretched(q, e)]);
    for (const g of lids) {
      for (let i = 0; i < g.floor.length; i++) {
        if (!inside(p, g, i)) continue;
        out.push([Array.from(g.elements.subarray(g.size * i, g.size * (i + 1))), (q) => inside(q, g, i)]);
      }
    }
    return out;
  }

  // t lowered so that it recovers along each edge by at most fade * rest length / larger displacement of its ends.
  const heap = [];
  function fadeOut() {
    for (let u = 0; u < n; u++) best[u] = t[u] < 1 ? t[u] : Infinity;
    heap.length = 0;
    const push = (key, u) => {
      heap.push([key, u]);
      let i = heap.length - 1;
      while (i > 0) {
        const up = (i - 1) >> 1;
        if (heap[up][0] <= heap[i][0]) break;
        [heap[up], heap[i]] = [heap[i], heap[up]]; i = up;
      }
    };
    const pop = () => {
      const top = heap[0], last = heap.pop();
      if (heap.length) {
        heap[0] = last;
        let i = 0;
        for (;;) {
          const l = 2 * i + 1, r = l + 1;
          let m = i;
          if (l < heap.length && heap[l][0] < heap[m][0]) m = l;
          if (r < heap.length && heap[r][0] < heap[m][0]) m = r;
          if (m === i) break;
          [heap[m], heap[i]] = [heap[i], heap[m]]; i = m;
        }
      }
      return top;
    };
    for (let u = 0; u < n; u++) if (best[u] < 1) push(best[u], u);
    const reach = (u) => Math.hypot(d[3 * u], d[3 * u + 1], d[3 * u + 2]);
    while (heap.length) {
      const [key, u] = pop();
      if (key > best[u]) continue;
      for (let k = degree[u]; k < degree[u + 1]; k++) {
        const x = nbr[k], e = nbrEdge[k];
        const next = key + spec.fade * restLengths[e] / Math.max(Math.max(reach(u), reach(x)), 1e-12);
        if (next < best[x] && next < 1) { best[x] = next; push(next, x); }
      }
    }
    for (let u = 0; u < n; u++) if (best[u] < t[u]) t[u] = best[u];
  }

  // out (V*3, the view's vertices after the lid guard) held intact, in place.
  function apply(out) {
    for (let i = 0; i < 3 * n; i++) { v[i] = out[i]; d[i] = out[i] - rest[i]; }
    t.fill(1);
    for (let round = 0; round <= spec.rounds + n; round++) {
      const bad = faulty(v);
      if (!bad.length) break;
      scale.fill(1);
      for (const [ids, test] of bad) {
        if (round >= spec.rounds) { for (const u of ids) scale[u] = 0; continue; }     // still torn: at rest
        let low = 0, high = 1;
        for (let s = 0; s < spec.bisections; s++) {
          const mid = 0.5 * (low + high);
          // Only the element's own vertices move: each element scaled by its own fraction.
          for (const u of ids) for (let c = 0; c < 3; c++) w[3 * u + c] = rest[3 * u + c] + mid * t[u] * d[3 * u + c];
          if (test(w)) high = mid; else low = mid;
        }
        for (const u of ids) if (low < scale[u]) scale[u] = low;
      }
      for (let u = 0; u < n; u++) t[u] *= scale[u];
      fadeOut();
      for (let u = 0; u < n; u++) for (let c = 0; c < 3; c++) v[3 * u + c] = rest[3 * u + c] + t[u] * d[3 * u + c];
    }
    for (let i = 0; i < 3 * n; i++) out[i] = v[i];
  }

  return { apply };
}
