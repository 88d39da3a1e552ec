// A bounding volume hierarchy over a triangle mesh, flattened into float textures for the at-rest
// path tracer (rest.glsl.js), after three-mesh-bvh's layout: nodes in depth-first order, a
// node's left child right after it, the right child's index stored in the node.
//
// Node k is two RGBA32F texels: (lo.xyz, a), (hi.xyz, b). An inner node has b >= 0 (its split
// axis) and a = the index of its right child; a leaf has b = -count and a = its first triangle in
// the reordered triangle list. Triangle i is three texels of corners (xyz, 0) and three of vertex
// normals, at texels 3i, 3i + 1, 3i + 2 of rows TEXTURE_WIDTH wide. Positions world xyz.

/** Texels per row of the node and triangle textures. */
export const TEXTURE_WIDTH = 4096;
/** Triangles a leaf holds at most. */
export const LEAF_SIZE = 4;
/** Depth of the traversal stack in the shader; the build never goes deeper. */
export const MAX_DEPTH = 40;
const BINS = 16;

/**
 * Build a BVH by binned SAH over triangle centroids.
 * @param {Float32Array} positions  n*3 world xyz
 * @param {Uint32Array|Int32Array} indices  3m vertex indices
 * @returns {{nodes: Float32Array, order: Uint32Array, nodeCount: number, depth: number}}
 *   nodes: 8 floats per node as laid out above; order: the triangles in leaf order
 */
export function buildBvh(positions, indices) {
  const m = indices.length / 3;
  const lo = new Float32Array(m * 3), hi = new Float32Array(m * 3), cen = new Float32Array(m * 3);
  for (let t = 0; t < m; t++) {
    for (let a = 0; a < 3; a++) {
      const p0 = positions[indices[3 * t] * 3 + a], p1 = positions[indices[3 * t + 1] * 3 + a], p2 = positions[indices[3 * t + 2] * 3 + a];
      lo[3 * t + a] = Math.min(p0, p1, p2);
      hi[3 * t + a] = Math.max(p0, p1, p2);
      cen[3 * t + a] = (lo[3 * t + a] + hi[3 * t + a]) / 2;
    }
  }
  const order = new Uint32Array(m);
  for (let t = 0; t < m; t++) order[t] = t;
  const nodes = [];
  let depth = 0;
  const binCount = new Int32Array(BINS);
  const binLo = new Float64Array(BINS * 3), binHi = new Float64Array(BINS * 3);
  const boxOf = (start, end) => {
    const b = [Infinity, Infinity, Infinity, -Infinity, -Infinity, -Infinity];
    for (let i = start; i < end; i++) {
      const t = order[i];
      for (let a = 0; a < 3; a++) { b[a] = Math.min(b[a], lo[3 * t + a]); b[3 + a] = Math.max(b[3 + a], hi[3 * t + a]); }
    }
    return b;
  };
  const area = (x, y, z) => (x > 0 && y > 0 && z > 0 ? x * y + y * z + z * x : 0);
  // The best split of order[start, end): [axis, position in the centroids' range] or null.
  const bestSplit = (start, end) => {
    const c = [Infinity, Infinity, Infinity, -Infinity, -Infinity, -Infinity];
    for (let i = start; i < end; i++) {
      const t = order[i];
      for (let a = 0; a < 3; a++) { c[a] = Math.min(c[a], cen[3 * t + a]); c[3 + a] = Math.max(c[3 + a], cen[3 * t + a]); }
    }
    let best = null, bestCost = Infinity;
    for (let a = 0; a < 3; a++) {
      const extent = c[3 + a] - c[a];
      if (!(extent > 0)) continue;
      binCount.fill(0); binLo.fill(Infinity); binHi.fill(-Infinity);
      for (let i = start; i < end; i++) {
        const t = order[i];
        const b = Math.min(BINS - 1, Math.floor(((cen[3 * t + a] - c[a]) / extent) * BINS));
        binCount[b]++;
        for (let k = 0; k < 3; k++) {
          binLo[3 * b + k] = Math.min(binLo[3 * b + k], lo[3 * t + k]);
          binHi[3 * b + k] = Math.max(binHi[3 * b + k], hi[3 * t + k]);
        }
      }
      // Sweep from the right for the suffix costs, then from the left.
      const right = new Float64Array(BINS);
      let n = 0;
      const r = [Infinity, Infinity, Infinity, -Infinity, -Infinity, -Infinity];
      for (let b = BINS - 1; b > 0; b--) {
        n += binCount[b];
        for (let k = 0; k < 3; k++) { r[k] = Math.min(r[k], binLo[3 * b + k]); r[3 + k] = Math.max(r[3 + k], binHi[3 * b + k]); }
        right[b] = n * area(r[3] - r[0], r[4] - r[1], r[5] - r[2]);
      }
      n = 0;
      const l = [Infinity, Infinity, Infinity, -Infinity, -Infinity, -Infinity];
      for (let b = 0; b < BINS - 1; b++) {
        n += binCount[b];
        for (let k = 0; k < 3; k++) { l[k] = Math.min(l[k], binLo[3 * b + k]); l[3 + k] = Math.max(l[3 + k], binHi[3 * b + k]); }
        const cost = n * area(l[3] - l[0], l[4] - l[1], l[5] - l[2]) + right[b + 1];
        if (n > 0 && n < end - start && cost < bestCost) { bestCost = cost; best = [a, c[a] + ((b + 1) / BINS) * extent]; }
      }
    }
    return best;
  };
  // Depth first: a node's left subtree is written before its right sibling.
  const build = (start, end, level) => {
    depth = Math.max(depth, level);
    const k = nodes.length;
    const box = boxOf(start, end);
    nodes.push(box);
    const split = end - start > LEAF_SIZE && level < MAX_DEPTH - 1 ? bestSplit(start, end) : null;
    if (!split) { box.push(start, -(end - start)); return; }
    const [axis, at] = split;
    let i = start, j = end - 1;
    while (i <= j) {
      if (cen[3 * order[i] + axis] < at) i++;
      else { const s = order[i]; order[i] = order[j]; order[j] = s; j--; }
    }
    if (i === start || i === end) i = (start + end) >> 1;  // centroids on a bin edge: halve
    build(start, i, level + 1);
    box.push(nodes.length, axis);
    build(i, end, level + 1);
  };
  if (m > 0) build(0, m, 1);
  const flat = new Float32Array(nodes.length * 8);
  nodes.forEach((b, k) => flat.set([b[0], b[1], b[2], b[6], b[3], b[4], b[5], b[7]], 8 * k));
  return { nodes: flat, order, nodeCount: nodes.length, depth };
}

/**
 * The BVH's textures' contents: nodes (2 texels each) and triangles in leaf order (3 corner texels
 * and 3 normal texels each), each padded to whole rows of TEXTURE_WIDTH RGBA32F texels.
 * @param {Float32Array} positions  n*3 world xyz
 * @param {Float32Array} normals    n*3 unit vertex normals
 * @param {Uint32Array|Int32Array} indices  3m
 * @returns {{nodes: {data: Float32Array, height: number}, corners: {data, height},
 *   normals: {data, height}, triangleCount: number, nodeCount: number, depth: number}}
 */
export function flattenBvh(positions, normals, indices) {
  const bvh = buildBvh(positions, indices);
  const m = indices.length / 3;
  const rows = (texels) => Math.max(1, Math.ceil(texels / TEXTURE_WIDTH));
  const padded = (texels) => new Float32Array(rows(texels) * TEXTURE_WIDTH * 4);
  const nodes = padded(2 * bvh.nodeCount);
  nodes.set(bvh.nodes);
  const corners = padded(3 * m), vn = padded(3 * m);
  for (let i = 0; i < m; i++) {
    const t = bvh.order[i];
    for (let c = 0; c < 3; c++) {
      const v = indices[3 * t + c];
      for (let a = 0; a < 3; a++) {
        corners[(3 * i + c) * 4 + a] = positions[3 * v + a];
        vn[(3 * i + c) * 4 + a] = normals[3 * v + a];
      }
    }
  }
  return {
    nodes: { data: nodes, height: rows(2 * bvh.nodeCount) },
    corners: { data: corners, height: rows(3 * m) },
    normals: { data: vn, height: rows(3 * m) },
    triangleCount: m, nodeCount: bvh.nodeCount, depth: bvh.depth, order: bvh.order,
  };
}

/**
 * Closest hit of rays against a flattened BVH, walked as the shader walks it (for tests and
 * for counting the walk's work).
 * @param {ReturnType<typeof flattenBvh>} flat
 * @param {number[]} origin  world xyz
 * @param {number[]} dir     world xyz, any length (t in its units)
 * @param {number} tMax
 * @param {{anyHit?: boolean, counts?: {nodes: number, triangles: number}}} [options]  the first
 *   hit found (a shadow ray), and counts to add the nodes visited and triangles tested to
 * @returns {{t: number, triangle: number, u: number, v: number} | null}  triangle in the
 *   original mesh's numbering; u, v the barycentrics of corners 1 and 2
 */
export function closestHit(flat, origin, dir, tMax = Infinity, { anyHit = false, counts = null } = {}) {
  const N = flat.nodes.data, C = flat.corners.data;
  const inv = dir.map((d) => 1 / d);
  const slab = (k) => {
    let t0 = 0, t1 = best ? best.t : tMax;
    for (let a = 0; a < 3; a++) {
      const ta = (N[8 * k + a] - origin[a]) * inv[a], tb = (N[8 * k + 4 + a] - origin[a]) * inv[a];
      t0 = Math.max(t0, Math.min(ta, tb));
      t1 = Math.min(t1, Math.max(ta, tb));
    }
    return t0 <= t1;
  };
  let best = null;
  const stack = [0];
  if (!flat.triangleCount) return null;
  while (stack.length) {
    const k = stack.pop();
    if (counts) counts.nodes++;
    if (!slab(k)) continue;
    const a = N[8 * k + 3], b = N[8 * k + 7];
    if (b >= 0) {
      // Nearer child first: pushed last.
      if (dir[b] < 0) stack.push(k + 1, a); else stack.push(a, k + 1);
      continue;
    }
    for (let i = a; i < a - b; i++) {
      if (counts) counts.triangles++;
      const h = intersectTriangle(C, i, origin, dir, best ? best.t : tMax);
      if (h) {
        best = { ...h, triangle: flat.order[i] };
        if (anyHit) return best;
      }
    }
  }
  return best;
}

/** Moller-Trumbore against triangle i of the corner texels; a hit with 0 < t < tMax or null. */
function intersectTriangle(C, i, o, d, tMax) {
  const p = (c, a) => C[(3 * i + c) * 4 + a];
  const e1 = [0, 1, 2].map((a) => p(1, a) - p(0, a)), e2 = [0, 1, 2].map((a) => p(2, a) - p(0, a));
  const s = [0, 1, 2].map((a) => o[a] - p(0, a));
  const cross = (x, y) => [x[1] * y[2] - x[2] * y[1], x[2] * y[0] - x[0] * y[2], x[0] * y[1] - x[1] * y[0]];
  const dot = (x, y) => x[0] * y[0] + x[1] * y[1] + x[2] * y[2];
  const pv = cross(d, e2);
  const det = dot(e1, pv);
  if (det === 0) return null;
  const u = dot(s, pv) / det;
  if (u < 0 || u > 1) return null;
  const q = cross(s, e1);
  const v = dot(d, q) / det;
  if (v < 0 || u + v > 1) return null;
  const t = dot(e2, q) / det;
  return t > 0 && t < tMax ? { t, u, v } : null;
}
