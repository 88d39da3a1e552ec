// The walls' baked colour vectors, lightly denoised for display.
//
// A bake traces a few hundred paths per wall vertex, so the indirect part carries ~15-20 % noise per
// vertex (head demo, 256 paths); one step of neighbour averaging over the wall mesh's edges cuts the
// error against a 2048-path reference from 17 % to 11 %, more steps blur real structure (contact
// shadows, corners) and raise it again. The direct part is left sharp.

/**
 * Vertex neighbours of a triangle mesh as CSR arrays.
 * @param {Uint32Array|Int32Array} indices  3m vertex indices
 * @param {number} vertexCount
 * @returns {{start: Int32Array, list: Int32Array}}  neighbours of v: list[start[v] .. start[v+1])
 */
export function vertexNeighbours(indices, vertexCount) {
  const sets = Array.from({ length: vertexCount }, () => new Set());
  for (let t = 0; t < indices.length; t += 3) {
    for (let e = 0; e < 3; e++) {
      const a = indices[t + e];
      const b = indices[t + ((e + 1) % 3)];
      sets[a].add(b);
      sets[b].add(a);
    }
  }
  const start = new Int32Array(vertexCount + 1);
  for (let v = 0; v < vertexCount; v++) start[v + 1] = start[v] + sets[v].size;
  const list = new Int32Array(start[vertexCount]);
  sets.forEach((s, v) => list.set([...s], start[v]));
  return { start, list };
}

/**
 * One step of neighbour averaging, `(1 - weight) * own + weight * mean of neighbours`, of RGB
 * values at the vertices, for every level (row) at once.
 * @param {Float32Array} values  levels * vertexCount * 3, row-major (level, vertex, channel)
 * @param {{start: Int32Array, list: Int32Array}} neighbours  from vertexNeighbours
 * @param {number} weight  0 keeps the values
 * @returns {Float32Array} same layout
 */
export function smoothOverEdges(values, neighbours, weight) {
  const { start, list } = neighbours;
  const n = start.length - 1;
  const out = new Float32Array(values.length);
  for (let base = 0; base < values.length; base += n * 3) {
    for (let v = 0; v < n; v++) {
      const k = start[v + 1] - start[v];
      for (let c = 0; c < 3; c++) {
        const own = values[base + v * 3 + c];
        if (!k) { out[base + v * 3 + c] = own; continue; }
        let sum = 0;
        for (let i = start[v]; i < start[v + 1]; i++) sum += values[base + list[i] * 3 + c];
        out[base + v * 3 + c] = (1 - weight) * own + (weight * sum) / k;
      }
    }
  }
  return out;
}

/**
 * The walls with their indirect radiance smoothed one step and the total's indirect part with it
 * (total - indirect, the direct light, is kept as baked).
 * @param {{total: Float32Array, indirect: Float32Array, indices, vertexCount: number}} walls
 * @param {number} [weight]
 * @returns {{total: Float32Array, indirect: Float32Array}}
 */
export function denoiseWalls(walls, weight = 0.5) {
  const nb = vertexNeighbours(walls.indices, walls.vertexCount);
  const indirect = smoothOverEdges(walls.indirect, nb, weight);
  const total = new Float32Array(walls.total.length);
  for (let i = 0; i < total.length; i++) total[i] = walls.total[i] - walls.indirect[i] + indirect[i];
  return { total, indirect };
}
