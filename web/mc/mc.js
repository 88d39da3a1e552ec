/**
 * Marching cubes over a scalar volume: the isosurface the viewer shows for one isovalue.
 *
 * Frames (docs/design.md): the volume is a C-order Float32Array (or a Uint16Array / Uint8Array of
 * stored samples, the isovalue then in their units: web/page/loader.js) `values[k][j][i]` = (z, y, x) of
 * dims `[W, H, D]` (sample counts along x, y, z). Voxel (k, j, i) sits at world
 * `origin + (i * sx, j * sy, k * sz)`; `spacing` and `origin` are given in xyz order, in world
 * units. Every output position and normal is in world xyz.
 *
 * The surface bounds the region `f > iso`. Normals are smooth: the volume's gradient by central
 * differences at the two samples of the cut edge, interpolated to the vertex, negated so that it
 * points out of `f > iso` (along -grad f). Triangles wind counter-clockwise seen from outside
 * (their cross product points the way the normals do). A sample equal to `iso` counts as outside,
 * so an edge is cut only where its ends differ in side and never divides by zero.
 *
 * Speed: a min/max per 4^3 brick of cells (`buildIndex`, once per volume) lets `extract` visit only
 * the bricks the isovalue cuts. Edges shared by neighbouring cells get one vertex (an indexed mesh);
 * the vertex ids live in a ring of a few z planes, not a whole-volume array. Output and scratch
 * buffers grow only and are reused when the previous result is passed back as `out`.
 *
 * Ambiguous faces (two diagonal corners inside) always separate the inside corners, on both cells
 * that share the face, so the mesh is closed wherever it does not reach the volume's border.
 */

import { BRICK, TABLE_CODE, VolumeShapeError, VolumeValueError, caseTable } from './tables.js';
import {
  BOX_V, brickAt, brickCutCells, buildIndex, checkVolume, listCutBricks, prepareNeighbours,
} from './brick-index.js';
import { createBuffers, extractBricks, grow, prepareRing } from './bricks.js';

// The tables (tables.js), the brick index (brick-index.js) and the pass over the cut bricks
// (bricks.js) live in modules of their own; the engines, the workers and the tests take them
// from here.
export { BRICK, VolumeShapeError, VolumeValueError, buildIndex, caseTable, checkVolume };

/**
 * The checks `extract` makes of its arguments (shared by the wasm engine, web/mc/wasm.js).
 * Returns the slab's cell layers [kStart, kEnd]; throws VolumeShapeError or VolumeValueError.
 */
export function checkExtract(volume, dims, spacing, origin, index, slab, options) {
  checkVolume(volume, dims);
  const [W, H, D] = dims;
  if (!index || !index.dims || index.dims[0] !== W || index.dims[1] !== H || index.dims[2] !== D) {
    throw new VolumeShapeError(`index was built for dims ${index && index.dims}, volume has ${dims}`);
  }
  if (!spacing || spacing.length !== 3 || !spacing.every((s) => s > 0 && s < Infinity)) {
    throw new VolumeShapeError(`spacing ${spacing} must be 3 positive numbers`);
  }
  if (!origin || origin.length !== 3 || !origin.every(Number.isFinite)) {
    throw new VolumeShapeError(`origin ${origin} must be 3 finite numbers`);
  }
  const [kStart, kEnd] = slab || [0, D - 1];
  if (!(Number.isInteger(kStart) && Number.isInteger(kEnd) && kStart % BRICK === 0 && kStart >= 0 &&
        kStart <= kEnd && kEnd <= D - 1)) {
    throw new VolumeShapeError(`slab ${slab} must be cell layers [kStart, kEnd] with kStart a multiple of ` +
      `${BRICK} and 0 <= kStart <= kEnd <= ${D - 1}`);
  }
  const sampleBase = options?.sampleBase ?? 0;
  if (!(Number.isInteger(sampleBase) && sampleBase >= 0 && sampleBase + W * H * D <= 2 ** 32)) {
    throw new VolumeShapeError(`sampleBase ${sampleBase} must be a whole number >= 0 with sampleBase + ` +
      `${W * H * D} samples <= 2^32, so that every cell's sample index fits 32 bits`);
  }
  return [kStart, kEnd];
}

/**
 * Extract the isosurface `f = iso` as an indexed triangle mesh in world coordinates.
 *
 * Parameters
 * ----------
 * volume : Float32Array, Uint16Array or Uint8Array, length W*H*D, C-order (z, y, x)
 * dims : [W, H, D] sample counts along x, y, z
 * spacing : [sx, sy, sz] world distance between samples along x, y, z
 * origin : [ox, oy, oz] world position of sample (0, 0, 0)
 * iso : number, the isovalue (same units as the volume)
 * index : the result of buildIndex(volume, dims)
 * out : optional, a previous result of extract; its buffers are reused and it is returned
 * slab : optional [kStart, kEnd], the cell layers k in [kStart, kEnd) to extract (default
 *   [0, D - 1]); kStart a multiple of BRICK. For workers that split a volume by z slabs: a slab
 *   makes its own vertices on plane kEnd, so the next slab's mesh repeats them (same positions and
 *   normals) instead of sharing them.
 *
 * Returns
 * -------
 * { positions: Float32Array (3n, world xyz), normals: Float32Array (3n, unit, world xyz, along
 *   -grad f), indices: Uint32Array (3m, counter-clockwise seen from outside), vertexCount: n,
 *   triangleCount: m, buffers }. The arrays are views of `buffers`, valid until the next
 *   extraction into the same `out`.
 *
 * Raises
 * ------
 * VolumeShapeError if the volume, dims, spacing, index or slab disagree.
 */
export function extract(volume, dims, spacing, origin, iso, index, out, slab) {
  const [kStart, kEnd] = checkExtract(volume, dims, spacing, origin, index, slab);
  const [W, H, D] = dims;
  const result = out || {};
  const buffers = result.buffers || createBuffers();
  result.buffers = buffers;
  prepareRing(buffers, W, H);
  const pass = {
    volume, W, H, D, WH: W * H, iso, kEnd,
    sx: spacing[0], sy: spacing[1], sz: spacing[2], ox: origin[0], oy: origin[1], oz: origin[2],
    hx: 0.5 / spacing[0], hy: 0.5 / spacing[1], hz: 0.5 / spacing[2], // central-difference factors
    gradients: new Float64Array(6),
  };
  let nv = 0;
  let ni = 0;
  if (iso < index.hi && iso >= index.lo && kEnd > kStart) {
    [nv, ni] = extractBricks(pass, index, buffers, kStart, kEnd);
  }
  return meshResult(result, buffers, nv, ni);
}

/** A cut cell makes 1 to CELL_BUCKETS triangles; extractCells lists the cells by that count. */
export const CELL_BUCKETS = 5;

/**
 * The cut cells of the isosurface `f = iso`, for a GPU to make the triangles of (cells.js's
 * CellTriangles): each cell as the C-order index of its corner-0 sample (i + W (j + H k),
 * plus `sampleBase`), and its case code (bit c set where corner c, at offset (c & 1, (c >> 1) & 1,
 * (c >> 2) & 1), is inside, f > iso), the cells listed by their triangle count t = 1..5
 * (caseTable.counts), bucket after bucket. Cells in the order extract() visits them (bricks
 * and cells highest (k, j, i) first), so web/mc/wasm.js gives the same lists.
 *
 * Parameters
 * ----------
 * volume, dims, iso, index, slab : as extract()
 * out : optional, a previous result of extractCells; its buffers are reused and it is returned
 * options : optional {sampleBase: number}, the samples before this volume's first in the one the
 *   GPU holds (a slab's offset; sampleBase + W H D <= 2^32)
 *
 * Returns
 * -------
 * { cells: Uint32Array (n), cases: Uint8Array (n), counts: Int32Array (CELL_BUCKETS), cells with
 *   1..5 triangles, cellCount: n, triangleCount, buffers }; views valid until the next
 *   extraction into the same `out`.
 *
 * Raises
 * ------
 * VolumeShapeError if the volume, dims, index, slab or sampleBase disagree.
 */
export function extractCells(volume, dims, iso, index, out, slab, options) {
  const [kStart, kEnd] = checkExtract(volume, dims, [1, 1, 1], [0, 0, 0], index, slab, options);
  const [W, H] = dims;
  const WH = W * H;
  const sampleBase = options?.sampleBase ?? 0;
  const result = out || {};
  const buffers = result.buffers || { cells: [], cases: [], scratch: createBuffers() };
  result.buffers = buffers;
  const counts = new Int32Array(CELL_BUCKETS);
  const lists = Array.from({ length: CELL_BUCKETS }, (_, t) => ({
    cells: buffers.cells[t] || new Uint32Array(1024), cases: buffers.cases[t] || new Uint8Array(1024),
  }));
  if (iso < index.hi && iso >= index.lo && kEnd > kStart) {
    // The imported tables read per cell through locals: V8 checks an imported binding on every read.
    const tableCode = TABLE_CODE;
    const caseCounts = caseTable.counts;
    const [nbx, nby] = index.bricks;
    const scratch = buffers.scratch;
    prepareNeighbours(scratch, nbx, nby);
    const { cellWords, cut, box } = scratch;
    const bricks = listCutBricks(index, iso, kStart, kEnd, scratch);
    for (let q = 0; q < bricks; q++) {
      brickAt(scratch.cutList[q], index, W, H, kEnd, box);
      const vBrick = box[BOX_V];
      brickCutCells(volume, W, WH, iso, scratch, nbx, nby);
      for (let half = 1; half >= 0; half--) {
        let m = cut[half];
        while (m !== 0) {
          const bit = 31 - Math.clz32(m);
          m ^= 1 << bit;
          const li = bit & 3;
          const lj = (bit >> 2) & 3;
          const lk = (bit >> 4) + 2 * half;
          const code = tableCode[(cellWords[4 * lk + lj] >>> (4 * li)) & 255];
          const t = caseCounts[code] - 1;
          const list = lists[t];
          if (counts[t] === list.cells.length) {
            list.cells = grow(list.cells, counts[t] + 1);
            list.cases = grow(list.cases, counts[t] + 1);
          }
          list.cells[counts[t]] = sampleBase + vBrick + li + lj * W + lk * WH;
          list.cases[counts[t]] = code;
          counts[t]++;
        }
      }
    }
  }
  buffers.cells = lists.map((l) => l.cells);
  buffers.cases = lists.map((l) => l.cases);
  return cellsResult(result, counts, (t) => lists[t].cells.subarray(0, counts[t]), (t) => lists[t].cases.subarray(0, counts[t]));
}

/**
 * Fill `result` with the buckets' cells and cases, one after the other, from `cellsOf(t)` and
 * `casesOf(t)` (t = 0..CELL_BUCKETS-1, `counts[t]` each), into its grow-only `buffers.all` pair.
 * Shared by both engines' extractCells().
 */
export function cellsResult(result, counts, cellsOf, casesOf) {
  const n = counts.reduce((a, c) => a + c, 0);
  const all = result.buffers.all || { cells: new Uint32Array(0), cases: new Uint8Array(0) };
  if (all.cells.length < n) all.cells = new Uint32Array(Math.max(n, 2 * all.cells.length, 1024));
  if (all.cases.length < n) all.cases = new Uint8Array(Math.max(n, 2 * all.cases.length, 1024));
  result.buffers.all = all;
  let at = 0;
  let triangles = 0;
  for (let t = 0; t < CELL_BUCKETS; t++) {
    all.cells.set(cellsOf(t), at);
    all.cases.set(casesOf(t), at);
    at += counts[t];
    triangles += (t + 1) * counts[t];
  }
  result.cells = all.cells.subarray(0, n);
  result.cases = all.cases.subarray(0, n);
  result.counts = counts;
  result.cellCount = n;
  result.triangleCount = triangles;
  return result;
}

/**
 * Point `result` at the first `nv` vertices and `ni` indices of `buffers` (views, no copies).
 * Shared by both engines' extract().
 */
export function meshResult(result, buffers, nv, ni) {
  result.positions = buffers.positions.subarray(0, 3 * nv);
  result.normals = buffers.normals.subarray(0, 3 * nv);
  result.indices = buffers.indices.subarray(0, ni);
  result.vertexCount = nv;
  result.triangleCount = ni / 3;
  return result;
}
