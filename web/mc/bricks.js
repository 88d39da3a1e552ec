/**
 * The one pass of marching cubes over the cut bricks (web/mc/mc.js's extract): vertex ids in a ring
 * of z planes, the triangles of each cut cell, then the brick's vertices (positions and gradient
 * normals). Also the grow-only buffers both of mc.js's extractions reuse. Frames and conventions
 * as in mc.js.
 */

import { BRICK, EDGE_AXIS, EDGE_OWNER, TABLE_CODE, caseTable } from './tables.js';
import {
  BOX_LENGTH, BOX_V, BOX_X0, BOX_X1, BOX_Y0, BOX_Y1, BOX_Z0, BOX_Z1, ROW, brickAt, brickCutCells,
  listCutBricks, prepareNeighbours,
} from './brick-index.js';

// ---------------------------------------------------------------------------------------------
// Extraction
//
// One pass over the cut bricks, in descending (z, y, x) order of bricks and of cells in a brick:
// when a cell is reached, every cell that owns one of its edges (the owner of an edge is the cell
// at its corner 0, which lies at a larger or equal i, j and k) has been visited, so the cell makes
// the vertices of the three edges at its corner 0 and writes its triangles at once. No list of cut
// cells, no second pass.
//
// The cells' case codes come from the sign words of brickCutCells (brick-index.js), in the nibble
// corner order that TABLE_CODE (tables.js) translates. The tables read per cell are this
// module's own, not exported: V8 checks an exported or imported binding on every read.

// z planes of vertex ids kept at once (a power of two: plane k lives at ring slot k & (RING - 1)).
// A brick layer reads its 5 sample planes; the top one was written by the layer above.
const RING_PLANES = 8;
// Upper bounds of what one brick adds: a vertex per edge of its (BRICK + 1)^3 samples, 5
// triangles per cell.
const BRICK_VERTICES = 3 * (BRICK + 1) ** 3;
const BRICK_INDICES = 15 * BRICK ** 3;
/** For a nibble-order code, 3 x its triangle count. */
const CORNER_COUNT = new Uint8Array(256);
for (let p = 0; p < 256; p++) CORNER_COUNT[p] = 3 * caseTable.counts[TABLE_CODE[p]];

/** `array` itself if it holds `needed` elements, else a longer copy (at least doubled). */
export function grow(array, needed) {
  if (array.length >= needed) return array;
  const bigger = new array.constructor(Math.max(needed, 2 * array.length, 1024));
  bigger.set(array);
  return bigger;
}

/** Grow-only buffers reused from one extraction to the next. */
export function createBuffers() {
  return {
    positions: new Float32Array(0),
    normals: new Float32Array(0),
    indices: new Uint32Array(0),
    edgeIds: new Uint32Array(0), // vertex id per (ring plane, j, i, axis)
    rowBits: new Int32Array(ROW * ROW), // sign words of a brick's sample rows, (k, j)
    cellWords: new Int32Array(BRICK * BRICK), // corner words of its cell rows, (k, j)
    cut: new Int32Array(2), // its cut cells' bits (brickCutCells)
    box: new Int32Array(BOX_LENGTH), // the brick at hand (brickAt)
    cutList: new Int32Array(0), // the bricks the isovalue cuts, in visiting order (listCutBricks)
    tasks: new Int32Array(3 * AXIS_TASKS), // its vertices' edges, per axis: taskOf() | (id - first) << 9
    taskCounts: new Int32Array(3), // ends of the three lists, for farFaceTasks
    aboveStamp: new Int32Array(0), // sign words shared with the next brick down and forward
    aboveRows: new Int32Array(0),
    behindStamp: new Int32Array(0),
    behindRows: new Int32Array(0),
    caseOffsets: null, // caseOffsets() for the last W and plane size
  };
}

/**
 * For every nibble-order case's triangle corners (code * 16 + q), the offset in edgeIds of the
 * cut edge from the cell's corner-0 entry: entries [0, 4096) where plane k + 1 follows plane k in
 * the ring, [4096, 8192) where plane k is the ring's last. Unused corners (q past the case's
 * triangles) point at the cell's own x edge: writing them is harmless, and saves a branch.
 */
function caseOffsets(W, planeStride, ringLength) {
  const offsets = new Int32Array(2 * 256 * 16);
  for (let p = 0; p < 256; p++) {
    for (let q = 0; q < CORNER_COUNT[p]; q++) {
      const e = caseTable.edges[TABLE_CODE[p] * 16 + q];
      const c = EDGE_OWNER[e];
      const inPlane = (((c >> 1) & 1) * W + (c & 1)) * 3 + EDGE_AXIS[e];
      const up = (c >> 2) & 1;
      offsets[p * 16 + q] = inPlane + up * planeStride;
      offsets[4096 + p * 16 + q] = inPlane + up * (planeStride - ringLength);
    }
  }
  return { W, planeStride, offsets };
}

/** The ring of vertex-id planes for a W x H volume in `buffers`, and its case offsets. */
export function prepareRing(buffers, W, H) {
  const planeStride = 3 * W * H;
  const ringLength = RING_PLANES * planeStride;
  buffers.edgeIds = grow(buffers.edgeIds, ringLength);
  const cached = buffers.caseOffsets;
  if (!cached || cached.W !== W || cached.planeStride !== planeStride) {
    buffers.caseOffsets = caseOffsets(W, planeStride, ringLength);
  }
}

// A vertex task: the cut edge's start sample relative to the brick's corner (9 bits), and above
// them the vertex id less the brick's first. A brick lists its x, y and z edges' tasks apart, at
// [0, AXIS_TASKS), [AXIS_TASKS, 2 AXIS_TASKS), ..., so each axis gets a loop of its own.
const AXIS_TASKS = 128; // >= (BRICK + 1)^3, the edges along one axis of a brick's samples
const taskOf = (li, lj, lk) => li | (lj << 3) | (lk << 6);

/**
 * The one pass over the cut bricks of cell layers [kStart, kEnd); returns [vertex count, index
 * count], the buffers hold the mesh. Per brick: (1) sign words of its sample rows; (2) a bit per
 * cut cell, from the words, without a branch per cell; (3) for each cut cell, highest bit first:
 * its case code, vertex ids for its cut corner-0 edges, its triangles; (4) the brick's vertices,
 * in a loop per edge axis free of data-dependent branches (positions and gradient normals).
 */
export function extractBricks(pass, index, buffers, kStart, kEnd) {
  const { volume, W, H, D, WH, iso, sx, sy, sz, ox, oy, oz } = pass;
  const [nbx, nby] = index.bricks;
  const planeStride = 3 * WH;
  const W3 = 3 * W;
  const { hx, hy, hz } = pass;
  const { edgeIds, cellWords, tasks, taskCounts } = buffers;
  const { offsets } = buffers.caseOffsets;
  let { positions, normals, indices } = buffers;
  prepareNeighbours(buffers, nbx, nby);
  let nv = 0;
  let ni = 0;
  const { box } = buffers;
  const bricks = listCutBricks(index, iso, kStart, kEnd, buffers);
  for (let q = 0; q < bricks; q++) {
    brickAt(buffers.cutList[q], index, W, H, kEnd, box);
    const x0 = box[BOX_X0], x1 = box[BOX_X1], y0 = box[BOX_Y0], y1 = box[BOX_Y1], z0 = box[BOX_Z0], z1 = box[BOX_Z1];
    if (3 * (nv + BRICK_VERTICES) > Math.min(positions.length, normals.length)) {
      buffers.positions = positions = grow(positions, 3 * (nv + BRICK_VERTICES));
      buffers.normals = normals = grow(normals, 3 * (nv + BRICK_VERTICES));
    }
    if (ni + BRICK_INDICES + 16 > indices.length) buffers.indices = indices = grow(indices, ni + BRICK_INDICES + 16);
    const vBrick = box[BOX_V];
    brickCutCells(volume, W, WH, iso, buffers, nbx, nby);
    const low = buffers.cut[0];
    const high = buffers.cut[1];
    // (3) The cut cells, highest (k, j, i) first: ids for their cut corner-0 edges (written
    // unconditionally, the count advanced by the cut bit), then their triangles.
    const first = nv;
    let nx = 0; // ends of the brick's x, y and z task lists
    let ny = AXIS_TASKS;
    let nz = 2 * AXIS_TASKS;
    const far = x1 === W - 1 || y1 === H - 1 || z1 === kEnd;
    for (let half = 1; half >= 0; half--) {
      let m = half === 1 ? high : low;
      while (m !== 0) {
        const bit = 31 - Math.clz32(m);
        m ^= 1 << bit;
        const li = bit & 3;
        const lj = (bit >> 2) & 3;
        const lk = (bit >> 4) + 2 * half;
        const code = (cellWords[4 * lk + lj] >>> (4 * li)) & 255;
        const slot = (z0 + lk) & (RING_PLANES - 1);
        const e0 = slot * planeStride + ((y0 + lj) * W + x0 + li) * 3;
        const task = taskOf(li, lj, lk);
        edgeIds[e0] = nv;
        tasks[nx] = task | ((nv - first) << 9);
        let cut = (code ^ (code >> 4)) & 1;
        nv += cut;
        nx += cut;
        edgeIds[e0 + 1] = nv;
        tasks[ny] = task | ((nv - first) << 9);
        cut = (code ^ (code >> 1)) & 1;
        nv += cut;
        ny += cut;
        edgeIds[e0 + 2] = nv;
        tasks[nz] = task | ((nv - first) << 9);
        cut = (code ^ (code >> 2)) & 1;
        nv += cut;
        nz += cut;
        if (far && (x0 + li === W - 2 || y0 + lj === H - 2 || z0 + lk === kEnd - 1)) {
          const e1 = e0 + (((slot + 1) & (RING_PLANES - 1)) - slot) * planeStride; // corner 4's entry
          taskCounts[0] = nx;
          taskCounts[1] = ny;
          taskCounts[2] = nz;
          nv = farFaceTasks(edgeIds, tasks, taskCounts, nv, first, li, lj, lk, x0 + li === W - 2, y0 + lj === H - 2,
            z0 + lk === kEnd - 1, TABLE_CODE[code], e0, e1, W3);
          nx = taskCounts[0];
          ny = taskCounts[1];
          nz = taskCounts[2];
        }
        // The first 9 corners written whatever the case (3 of 4 cut cells have at most 3
        // triangles), the count advanced by the case's: no loop exit to predict.
        const o = ((slot + 1) >> 3) * 4096 + code * 16;
        const count = CORNER_COUNT[code];
        indices[ni] = edgeIds[e0 + offsets[o]];
        indices[ni + 1] = edgeIds[e0 + offsets[o + 1]];
        indices[ni + 2] = edgeIds[e0 + offsets[o + 2]];
        indices[ni + 3] = edgeIds[e0 + offsets[o + 3]];
        indices[ni + 4] = edgeIds[e0 + offsets[o + 4]];
        indices[ni + 5] = edgeIds[e0 + offsets[o + 5]];
        indices[ni + 6] = edgeIds[e0 + offsets[o + 6]];
        indices[ni + 7] = edgeIds[e0 + offsets[o + 7]];
        indices[ni + 8] = edgeIds[e0 + offsets[o + 8]];
        for (let q = 9; q < count; q++) indices[ni + q] = edgeIds[e0 + offsets[o + q]];
        ni += count;
      }
    }
    // (4) The brick's vertices, one loop per edge axis. Central differences need a sample
    // either side of both ends of every edge; bricks on the volume's border take the general
    // path. The gradients are x 2 s (the h factors scale by 1 / 2 s), interpolated to the vertex.
    if (x0 > 0 && x1 < W - 1 && y0 > 0 && y1 < H - 1 && z0 > 0 && z1 < D - 1) {
      const px = ox + x0 * sx;
      const py = oy + y0 * sy;
      const pz = oz + z0 * sz;
      for (let q = 0; q < nx; q++) {
        const task = tasks[q];
        const li = task & 7;
        const lj = (task >> 3) & 7;
        const lk = (task >> 6) & 7;
        const v = vBrick + lk * WH + lj * W + li;
        const f0 = volume[v];
        const f1 = volume[v + 1];
        const t = (iso - f0) / (f1 - f0);
        const p = 3 * (first + (task >> 9));
        positions[p] = px + (li + t) * sx;
        positions[p + 1] = py + lj * sy;
        positions[p + 2] = pz + lk * sz;
        const ax = f1 - volume[v - 1];
        const ay = volume[v + W] - volume[v - W];
        const az = volume[v + WH] - volume[v - WH];
        const gx = (ax + t * (volume[v + 2] - f0 - ax)) * hx;
        const gy = (ay + t * (volume[v + 1 + W] - volume[v + 1 - W] - ay)) * hy;
        const gz = (az + t * (volume[v + 1 + WH] - volume[v + 1 - WH] - az)) * hz;
        const len2 = gx * gx + gy * gy + gz * gz;
        const scale = -1 / Math.sqrt(len2);
        normals[p] = gx * scale;
        normals[p + 1] = gy * scale;
        normals[p + 2] = gz * scale;
        if (!(len2 > 0 && len2 < Infinity)) setNormal(normals, p, gx, gy, gz, 0, f1 > f0);
      }
      for (let q = AXIS_TASKS; q < ny; q++) {
        const task = tasks[q];
        const li = task & 7;
        const lj = (task >> 3) & 7;
        const lk = (task >> 6) & 7;
        const v = vBrick + lk * WH + lj * W + li;
        const w = v + W;
        const f0 = volume[v];
        const f1 = volume[w];
        const t = (iso - f0) / (f1 - f0);
        const p = 3 * (first + (task >> 9));
        positions[p] = px + li * sx;
        positions[p + 1] = py + (lj + t) * sy;
        positions[p + 2] = pz + lk * sz;
        const ax = volume[v + 1] - volume[v - 1];
        const ay = f1 - volume[v - W];
        const az = volume[v + WH] - volume[v - WH];
        const gx = (ax + t * (volume[w + 1] - volume[w - 1] - ax)) * hx;
        const gy = (ay + t * (volume[w + W] - f0 - ay)) * hy;
        const gz = (az + t * (volume[w + WH] - volume[w - WH] - az)) * hz;
        const len2 = gx * gx + gy * gy + gz * gz;
        const scale = -1 / Math.sqrt(len2);
        normals[p] = gx * scale;
        normals[p + 1] = gy * scale;
        normals[p + 2] = gz * scale;
        if (!(len2 > 0 && len2 < Infinity)) setNormal(normals, p, gx, gy, gz, 1, f1 > f0);
      }
      for (let q = 2 * AXIS_TASKS; q < nz; q++) {
        const task = tasks[q];
        const li = task & 7;
        const lj = (task >> 3) & 7;
        const lk = (task >> 6) & 7;
        const v = vBrick + lk * WH + lj * W + li;
        const w = v + WH;
        const f0 = volume[v];
        const f1 = volume[w];
        const t = (iso - f0) / (f1 - f0);
        const p = 3 * (first + (task >> 9));
        positions[p] = px + li * sx;
        positions[p + 1] = py + lj * sy;
        positions[p + 2] = pz + (lk + t) * sz;
        const ax = volume[v + 1] - volume[v - 1];
        const ay = volume[v + W] - volume[v - W];
        const az = f1 - volume[v - WH];
        const gx = (ax + t * (volume[w + 1] - volume[w - 1] - ax)) * hx;
        const gy = (ay + t * (volume[w + W] - volume[w - W] - ay)) * hy;
        const gz = (az + t * (volume[w + WH] - f0 - az)) * hz;
        const len2 = gx * gx + gy * gy + gz * gz;
        const scale = -1 / Math.sqrt(len2);
        normals[p] = gx * scale;
        normals[p + 1] = gy * scale;
        normals[p + 2] = gz * scale;
        if (!(len2 > 0 && len2 < Infinity)) setNormal(normals, p, gx, gy, gz, 2, f1 > f0);
      }
    } else {
      const ends = [nx, ny, nz];
      for (let axis = 0; axis < 3; axis++) {
        for (let q = axis * AXIS_TASKS; q < ends[axis]; q++) {
          const task = tasks[q];
          addVertex(pass, positions, normals, first + (task >> 9), x0 + (task & 7), y0 + ((task >> 3) & 7),
            z0 + ((task >> 6) & 7), axis);
        }
      }
    }
  }
  return [nv, ni];
}

/**
 * Vertex ids and tasks of a last cell's edges on the far faces x = W-1, y = H-1 and the slab's end
 * z = kEnd, which no cell of this extraction has at corner 0. `code` is in the table's corner
 * order; e0 and e1 are the edgeIds entries of the cell's corners 0 and 4; `ends` holds the ends of
 * the brick's x, y and z task lists and is advanced. Returns the vertex count.
 */
function farFaceTasks(edgeIds, tasks, ends, nv, first, li, lj, lk, lastI, lastJ, lastK, code, e0, e1, W3) {
  const add = (entry, axis, task) => {
    edgeIds[entry] = nv;
    tasks[ends[axis]++] = task | ((nv - first) << 9);
    nv++;
  };
  const cut = (a, b) => ((code >> a) & 1) !== ((code >> b) & 1);
  if (lastI && cut(1, 3)) add(e0 + 4, 1, taskOf(li + 1, lj, lk));
  if (lastI && cut(1, 5)) add(e0 + 5, 2, taskOf(li + 1, lj, lk));
  if (lastJ && cut(2, 3)) add(e0 + W3, 0, taskOf(li, lj + 1, lk));
  if (lastJ && cut(2, 6)) add(e0 + W3 + 2, 2, taskOf(li, lj + 1, lk));
  if (lastK && cut(4, 5)) add(e1, 0, taskOf(li, lj, lk + 1));
  if (lastK && cut(4, 6)) add(e1 + 1, 1, taskOf(li, lj, lk + 1));
  if (lastI && lastJ && cut(3, 7)) add(e0 + W3 + 5, 2, taskOf(li + 1, lj + 1, lk));
  if (lastI && lastK && cut(5, 7)) add(e1 + 4, 1, taskOf(li + 1, lj, lk + 1));
  if (lastJ && lastK && cut(6, 7)) add(e1 + W3, 0, taskOf(li, lj + 1, lk + 1));
  return nv;
}

/**
 * Unit normal along -grad f into normals[p..p+2]; where the gradient vanishes, the cut edge's
 * own direction (axis 0 x, 1 y, 2 z) says which way f falls (`rising`: f grows along the axis).
 */
function setNormal(normals, p, gx, gy, gz, axis, rising) {
  const len2 = gx * gx + gy * gy + gz * gz;
  if (len2 > 0 && len2 < Infinity) {
    const scale = -1 / Math.sqrt(len2);
    normals[p] = gx * scale;
    normals[p + 1] = gy * scale;
    normals[p + 2] = gz * scale;
  } else {
    const s = rising ? -1 : 1;
    normals[p] = axis === 0 ? s : 0;
    normals[p + 1] = axis === 1 ? s : 0;
    normals[p + 2] = axis === 2 ? s : 0;
  }
}

/**
 * Write vertex `n` on the cut edge from sample (i, j, k) along `axis` (0 x, 1 y, 2 z), anywhere in
 * the volume (one-sided differences at its border): its world position, and its unit normal along
 * -grad f (grad f in value per world unit); returns n.
 */
function addVertex(pass, positions, normals, n, i, j, k, axis) {
  const { volume, W, H, D, WH } = pass;
  const v = k * WH + j * W + i;
  const step = axis === 0 ? 1 : axis === 1 ? W : WH;
  const w = v + step;
  const f0 = volume[v];
  const f1 = volume[w];
  const t = (pass.iso - f0) / (f1 - f0);
  const p = 3 * n;
  positions[p] = pass.ox + (i + (axis === 0 ? t : 0)) * pass.sx;
  positions[p + 1] = pass.oy + (j + (axis === 1 ? t : 0)) * pass.sy;
  positions[p + 2] = pass.oz + (k + (axis === 2 ? t : 0)) * pass.sz;
  const g = pass.gradients;
  gradient(volume, W, H, D, pass.sx, pass.sy, pass.sz, i, j, k, v, g, 0);
  gradient(volume, W, H, D, pass.sx, pass.sy, pass.sz, i + (axis === 0 ? 1 : 0), j + (axis === 1 ? 1 : 0),
    k + (axis === 2 ? 1 : 0), w, g, 3);
  setNormal(normals, p, g[0] + t * (g[3] - g[0]), g[1] + t * (g[4] - g[1]), g[2] + t * (g[5] - g[2]), axis, f1 > f0);
  return n;
}

/**
 * Gradient of the volume at sample (i, j, k) in value per world unit, xyz: central differences
 * inside, one-sided at the border. Written to g[o], g[o + 1], g[o + 2].
 */
function gradient(volume, W, H, D, sx, sy, sz, i, j, k, v, g, o) {
  const WH = W * H;
  if (i > 0 && i < W - 1) g[o] = (volume[v + 1] - volume[v - 1]) / (2 * sx);
  else if (i === 0) g[o] = (volume[v + 1] - volume[v]) / sx;
  else g[o] = (volume[v] - volume[v - 1]) / sx;
  if (j > 0 && j < H - 1) g[o + 1] = (volume[v + W] - volume[v - W]) / (2 * sy);
  else if (j === 0) g[o + 1] = (volume[v + W] - volume[v]) / sy;
  else g[o + 1] = (volume[v] - volume[v - W]) / sy;
  if (k > 0 && k < D - 1) g[o + 2] = (volume[v + WH] - volume[v - WH]) / (2 * sz);
  else if (k === 0) g[o + 2] = (volume[v + WH] - volume[v]) / sz;
  else g[o + 2] = (volume[v] - volume[v - WH]) / sz;
}
