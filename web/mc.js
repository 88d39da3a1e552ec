/**
 * Marching cubes over a scalar volume: the isosurface the viewer shows for one isovalue.
 *
 * Frames (docs/design.md): the volume is a C-order Float32Array `values[k][j][i]` = (z, y, x) of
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

/** Cells per brick side in the min/max index. */
export const BRICK = 4;

/** Raised when a volume's buffer, dims, spacing or index do not fit together. */
export class VolumeShapeError extends Error {
  constructor(message) {
    super(message);
    this.name = 'VolumeShapeError';
  }
}

/** Raised when a volume holds samples no isosurface can pass between (NaN or infinite). */
export class VolumeValueError extends Error {
  constructor(message) {
    super(message);
    this.name = 'VolumeValueError';
  }
}

// ---------------------------------------------------------------------------------------------
// The case table, derived once from the cube's geometry (no hand-typed 256 x 16 table).
// Corner c of a cell sits at offset (c & 1, (c >> 1) & 1, (c >> 2) & 1) in (i, j, k).
// Edge e = 4 * axis + n runs from its owner corner (the one with the smaller coordinate) along
// `axis` (0 = x, 1 = y, 2 = z). A cell's case code has bit c set when corner c is inside (f > iso).

const EDGE_AXIS = new Uint8Array(12);
const EDGE_OWNER = new Uint8Array(12); // owner corner of each edge

(function defineEdges() {
  let e = 0;
  for (let axis = 0; axis < 3; axis++) {
    for (let c = 0; c < 8; c++) {
      if (((c >> axis) & 1) === 0) {
        EDGE_AXIS[e] = axis;
        EDGE_OWNER[e] = c;
        e++;
      }
    }
  }
})();

function edgeBetween(a, b) {
  const owner = Math.min(a, b);
  const axis = Math.log2(Math.abs(a - b));
  for (let e = 0; e < 12; e++) if (EDGE_OWNER[e] === owner && EDGE_AXIS[e] === axis) return e;
  throw new Error(`corners ${a} and ${b} share no edge`);
}

/** The 6 faces, each as its 4 corners counter-clockwise seen from outside the cube. */
function cubeFaces() {
  const faces = [];
  for (let axis = 0; axis < 3; axis++) {
    const u = (axis + 1) % 3;
    const v = (axis + 2) % 3; // u x v = +axis
    for (const side of [0, 1]) {
      const uv = side === 1 ? [[0, 0], [1, 0], [1, 1], [0, 1]] : [[0, 0], [0, 1], [1, 1], [1, 0]];
      faces.push(uv.map(([a, b]) => (side << axis) | (a << u) | (b << v)));
    }
  }
  return faces;
}

/** Bit mask of the cube faces (2 * axis + side) edge e lies on. */
function edgeFaces(e) {
  const c = EDGE_OWNER[e];
  let mask = 0;
  for (let axis = 0; axis < 3; axis++) {
    if (axis !== EDGE_AXIS[e]) mask |= 1 << (2 * axis + ((c >> axis) & 1));
  }
  return mask;
}

/**
 * The loop vertex to fan from: the first whose fan has no triangle lying in a cube face. A loop
 * through all four cut edges of an ambiguous face would otherwise put a triangle in that face,
 * and the neighbour's twin triangle would make its edges non-manifold.
 */
function fanApex(loop) {
  const n = loop.length;
  for (let apex = 0; apex < n; apex++) {
    let flat = false;
    for (let t = 1; t + 1 < n; t++) {
      const a = loop[apex];
      const b = loop[(apex + t) % n];
      const c = loop[(apex + t + 1) % n];
      if (edgeFaces(a) & edgeFaces(b) & edgeFaces(c)) flat = true;
    }
    if (!flat) return apex;
  }
  throw new Error(`no fan of loop ${loop} keeps its triangles off the cube's faces`);
}

/**
 * Triangles of every case. On each face, seen from outside the cube, the surface's boundary runs
 * from an edge where the counter-clockwise walk round the face enters the inside to the next edge
 * where it leaves: that keeps the inside corners on its right, the boundary orientation of a
 * surface whose normal points out of `f > iso`, and on ambiguous faces it cuts off each inside
 * corner. The face segments chain into loops round the cube; each loop is fanned into triangles.
 */
function buildCaseTable() {
  const faces = cubeFaces();
  const counts = new Uint8Array(256);
  const edges = new Uint8Array(256 * 16);
  for (let code = 0; code < 256; code++) {
    const next = new Int8Array(12).fill(-1);
    for (const corners of faces) {
      const inside = corners.map((c) => (code >> c) & 1);
      for (let k = 0; k < 4; k++) {
        if (!(!inside[k] && inside[(k + 1) % 4])) continue;
        for (let ahead = 1; ahead < 4; ahead++) {
          const j = (k + ahead) % 4;
          if (inside[j] && !inside[(j + 1) % 4]) {
            next[edgeBetween(corners[k], corners[(k + 1) % 4])] = edgeBetween(corners[j], corners[(j + 1) % 4]);
            break;
          }
        }
      }
    }
    const seen = new Uint8Array(12);
    let n = 0;
    for (let start = 0; start < 12; start++) {
      if (next[start] < 0 || seen[start]) continue;
      const loop = [];
      for (let e = start; !seen[e]; e = next[e]) {
        seen[e] = 1;
        loop.push(e);
      }
      const apex = fanApex(loop);
      for (let t = 1; t + 1 < loop.length; t++) {
        edges[code * 16 + 3 * n] = loop[apex];
        edges[code * 16 + 3 * n + 1] = loop[(apex + t) % loop.length];
        edges[code * 16 + 3 * n + 2] = loop[(apex + t + 1) % loop.length];
        n++;
      }
    }
    counts[code] = n;
  }
  return { counts, edges };
}

const CASES = buildCaseTable();

/** Triangle count and edge triples of each case code (read-only; for tests and tools). */
export const caseTable = CASES;

// ---------------------------------------------------------------------------------------------
// The brick index

function checkVolume(volume, dims) {
  if (!(volume instanceof Float32Array)) throw new VolumeShapeError('volume must be a Float32Array');
  if (!dims || dims.length !== 3) throw new VolumeShapeError('dims must be [W, H, D]');
  const [W, H, D] = dims;
  for (const n of dims) {
    if (!Number.isInteger(n) || n < 2) throw new VolumeShapeError(`dims ${dims} must be integers >= 2`);
  }
  if (volume.length !== W * H * D) {
    throw new VolumeShapeError(`dims ${W}x${H}x${D} need ${W * H * D} samples, volume has ${volume.length}`);
  }
}

/**
 * Min and max of the samples of every brick of 4^3 cells, for skipping bricks an isovalue misses.
 *
 * Parameters
 * ----------
 * volume : Float32Array, length W*H*D, C-order (z, y, x)
 * dims : [W, H, D] sample counts along x, y, z
 *
 * Returns
 * -------
 * { dims, bricks: [nbx, nby, nbz], min: Float32Array, max: Float32Array, lo, hi }
 *   min/max are indexed ((bz * nby + by) * nbx + bx); brick b covers cells [4b, 4b + 4) and the
 *   samples [4b, 4b + 4] along each axis (clipped to the volume). lo/hi: the whole volume's range.
 *
 * Raises
 * ------
 * VolumeShapeError if the buffer does not hold W*H*D float32 samples or a dim is below 2.
 * VolumeValueError if a sample is NaN or infinite (the sample's side of the isovalue is undefined).
 */
export function buildIndex(volume, dims) {
  checkVolume(volume, dims);
  const [W, H, D] = dims;
  const nbx = Math.ceil((W - 1) / BRICK);
  const nby = Math.ceil((H - 1) / BRICK);
  const nbz = Math.ceil((D - 1) / BRICK);
  // Reduce along x, then y, then z; each brick's sample span overlaps the next by one sample.
  const rowMin = new Float32Array(D * H * nbx);
  const rowMax = new Float32Array(D * H * nbx);
  let poison = 0; // f * 0 is NaN exactly when f is NaN or infinite
  for (let r = 0; r < D * H; r++) {
    const v0 = r * W;
    for (let bx = 0; bx < nbx; bx++) {
      const end = Math.min(BRICK * bx + BRICK, W - 1);
      let lo = volume[v0 + BRICK * bx];
      let hi = lo;
      poison += lo * 0;
      for (let i = BRICK * bx + 1; i <= end; i++) {
        const f = volume[v0 + i];
        poison += f * 0;
        if (f < lo) lo = f;
        if (f > hi) hi = f;
      }
      rowMin[r * nbx + bx] = lo;
      rowMax[r * nbx + bx] = hi;
    }
  }
  if (poison !== 0) {
    let bad = 0;
    for (let v = 0; v < volume.length; v++) if (!Number.isFinite(volume[v])) bad++;
    throw new VolumeValueError(`volume has ${bad} non-finite samples (NaN or infinite): replace them before extracting`);
  }
  const colMin = new Float32Array(D * nby * nbx);
  const colMax = new Float32Array(D * nby * nbx);
  for (let k = 0; k < D; k++) {
    for (let by = 0; by < nby; by++) {
      const end = Math.min(BRICK * by + BRICK, H - 1);
      const dst = (k * nby + by) * nbx;
      colMin.set(rowMin.subarray((k * H + BRICK * by) * nbx, (k * H + BRICK * by + 1) * nbx), dst);
      colMax.set(rowMax.subarray((k * H + BRICK * by) * nbx, (k * H + BRICK * by + 1) * nbx), dst);
      for (let j = BRICK * by + 1; j <= end; j++) {
        const src = (k * H + j) * nbx;
        for (let bx = 0; bx < nbx; bx++) {
          if (rowMin[src + bx] < colMin[dst + bx]) colMin[dst + bx] = rowMin[src + bx];
          if (rowMax[src + bx] > colMax[dst + bx]) colMax[dst + bx] = rowMax[src + bx];
        }
      }
    }
  }
  const plane = nby * nbx;
  const min = new Float32Array(nbz * plane);
  const max = new Float32Array(nbz * plane);
  for (let bz = 0; bz < nbz; bz++) {
    const end = Math.min(BRICK * bz + BRICK, D - 1);
    const dst = bz * plane;
    min.set(colMin.subarray(BRICK * bz * plane, (BRICK * bz + 1) * plane), dst);
    max.set(colMax.subarray(BRICK * bz * plane, (BRICK * bz + 1) * plane), dst);
    for (let k = BRICK * bz + 1; k <= end; k++) {
      const src = k * plane;
      for (let b = 0; b < plane; b++) {
        if (colMin[src + b] < min[dst + b]) min[dst + b] = colMin[src + b];
        if (colMax[src + b] > max[dst + b]) max[dst + b] = colMax[src + b];
      }
    }
  }
  let lo = Infinity;
  let hi = -Infinity;
  for (let b = 0; b < min.length; b++) {
    if (min[b] < lo) lo = min[b];
    if (max[b] > hi) hi = max[b];
  }
  return { dims: [W, H, D], bricks: [nbx, nby, nbz], min, max, lo, hi };
}

// ---------------------------------------------------------------------------------------------
// Extraction

// z planes of vertex ids kept at once: a brick layer reads 5 planes while the next one is built.
const RING_PLANES = 12;
// Upper bounds of what one brick adds: a vertex per edge of its (BRICK + 1)^3 samples, its cells.
const BRICK_VERTICES = 3 * (BRICK + 1) ** 3;
const BRICK_CELLS = BRICK ** 3;

function grow(array, needed) {
  if (array.length >= needed) return array;
  const bigger = new array.constructor(Math.max(needed, 2 * array.length, 1024));
  bigger.set(array);
  return bigger;
}

/** Grow-only buffers reused from one extraction to the next. */
function createBuffers() {
  return {
    positions: new Float32Array(0),
    normals: new Float32Array(0),
    indices: new Uint32Array(0),
    edgeIds: new Uint32Array(0), // vertex id per (ring plane, j, i, axis)
    cellOffsets: new Int32Array(0), // cut cells, in brick-layer order: edgeIds offset of corner 0
    cellCodes: new Uint8Array(0), // ... and case code
    caseOffsets: null, // caseOffsets() for the last W and plane size
  };
}

/**
 * Extract the isosurface `f = iso` as an indexed triangle mesh in world coordinates.
 *
 * Parameters
 * ----------
 * volume : Float32Array, length W*H*D, C-order (z, y, x)
 * dims : [W, H, D] sample counts along x, y, z
 * spacing : [sx, sy, sz] world distance between samples along x, y, z
 * origin : [ox, oy, oz] world position of sample (0, 0, 0)
 * iso : number, the isovalue (same units as the volume)
 * index : the result of buildIndex(volume, dims)
 * out : optional, a previous result of extract; its buffers are reused and it is returned
 * slab : optional [kStart, kEnd], the cell layers k in [kStart, kEnd) to extract (default
 *   [0, D - 1]); kStart a multiple of BRICK. For workers that share a volume by z slabs: a slab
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
  const result = out || {};
  const buffers = result.buffers || createBuffers();
  result.buffers = buffers;
  const planeStride = 3 * W * H;
  const ringLength = RING_PLANES * planeStride;
  buffers.edgeIds = grow(buffers.edgeIds, ringLength);

  const pass = {
    volume, W, H, D, WH: W * H, iso, kEnd,
    sx: spacing[0], sy: spacing[1], sz: spacing[2], ox: origin[0], oy: origin[1], oz: origin[2],
    hx: 0.5 / spacing[0], hy: 0.5 / spacing[1], hz: 0.5 / spacing[2], // central-difference factors
    nbx: index.bricks[0], nby: index.bricks[1], bmin: index.min, bmax: index.max,
    buffers, masks: new Int32Array((BRICK + 1) ** 2), gradients: new Float64Array(6), nv: 0, nc: 0,
  };
  const nbz = index.bricks[2];
  const layerStart = new Int32Array(nbz + 1);
  const cached = buffers.caseOffsets;
  if (!cached || cached.W !== W || cached.planeStride !== planeStride) {
    buffers.caseOffsets = caseOffsets(W, planeStride, ringLength);
  }
  const { flat, wrapped } = buffers.caseOffsets;
  const wrapFrom = (RING_PLANES - 1) * planeStride; // cells in the ring's last plane reach plane 0
  let ni = 0;
  if (iso < index.hi && iso >= index.lo) {
    // Triangles of a layer need the vertices of the layer above: list one layer ahead.
    const bzStart = kStart / BRICK;
    const bzEnd = Math.ceil(kEnd / BRICK);
    for (let bz = bzStart; bz <= bzEnd; bz++) {
      if (bz < bzEnd) {
        layerStart[bz] = pass.nc;
        cutBrickLayer(pass, bz);
        layerStart[bz + 1] = pass.nc;
      }
      if (bz > bzStart) ni = emitTriangles(buffers, layerStart[bz - 1], layerStart[bz], ni, flat, wrapped, wrapFrom);
    }
  }
  const nv = pass.nv;
  result.positions = buffers.positions.subarray(0, 3 * nv);
  result.normals = buffers.normals.subarray(0, 3 * nv);
  result.indices = buffers.indices.subarray(0, ni);
  result.vertexCount = nv;
  result.triangleCount = ni / 3;
  return result;
}

/**
 * For every case's triangle corners (code * 16 + q), the offset in edgeIds of the cut edge from
 * the cell's corner-0 entry: `flat` where plane k + 1 follows plane k in the ring, `wrapped` where
 * plane k is the ring's last.
 */
function caseOffsets(W, planeStride, ringLength) {
  const flat = new Int32Array(256 * 16);
  const wrapped = new Int32Array(256 * 16);
  for (let q = 0; q < 256 * 16; q++) {
    const e = CASES.edges[q];
    const c = EDGE_OWNER[e];
    const inPlane = (((c >> 1) & 1) * W + (c & 1)) * 3 + EDGE_AXIS[e];
    const up = (c >> 2) & 1;
    flat[q] = inPlane + up * planeStride;
    wrapped[q] = inPlane + up * (planeStride - ringLength);
  }
  return { W, planeStride, flat, wrapped };
}

/**
 * Pass 1 over brick layer bz (cells with k in [4 bz, 4 bz + 4)): list the cut cells (case code and
 * edgeIds offset) and make the vertices of the edges they own: the three edges at their corner 0,
 * and for the last cells also the edges on the far faces (x = W-1, y = H-1, the slab's z = kEnd),
 * which no cell of this extraction has at corner 0.
 */
function cutBrickLayer(pass, bz) {
  const { volume, W, H, WH, iso, nbx, nby, bmin, bmax, masks, buffers, kEnd } = pass;
  const planeStride = 3 * WH;
  const edgeIds = buffers.edgeIds;
  let { positions, normals, cellOffsets, cellCodes } = buffers;
  let nv = pass.nv;
  let nc = pass.nc;
  const z0 = BRICK * bz;
  const z1 = Math.min(z0 + BRICK, kEnd);
  const row = BRICK + 1; // masks hold one bit per sample of the brick's (z, y) sample rows
  for (let by = 0; by < nby; by++) {
    const y0 = BRICK * by;
    const y1 = Math.min(y0 + BRICK, H - 1);
    for (let bx = 0; bx < nbx; bx++) {
      const b = (bz * nby + by) * nbx + bx;
      if (!(bmax[b] > iso && bmin[b] <= iso)) continue;
      if (3 * (nv + BRICK_VERTICES) > positions.length) {
        buffers.positions = positions = grow(positions, 3 * (nv + BRICK_VERTICES));
        buffers.normals = normals = grow(normals, 3 * (nv + BRICK_VERTICES));
      }
      if (nc + BRICK_CELLS > cellCodes.length) {
        buffers.cellCodes = cellCodes = grow(cellCodes, nc + BRICK_CELLS);
        buffers.cellOffsets = cellOffsets = grow(cellOffsets, nc + BRICK_CELLS);
      }
      const x0 = BRICK * bx;
      const x1 = Math.min(x0 + BRICK, W - 1);
      const span = x1 - x0;
      const full = (2 << span) - 1;
      for (let k = z0; k <= z1; k++) {
        for (let j = y0; j <= y1; j++) {
          const v = (k * H + j) * W + x0;
          let m;
          if (span === BRICK) {
            m = +(volume[v] > iso) | (+(volume[v + 1] > iso) << 1) | (+(volume[v + 2] > iso) << 2) |
              (+(volume[v + 3] > iso) << 3) | (+(volume[v + 4] > iso) << 4);
          } else {
            m = 0;
            for (let s = 0; s <= span; s++) m |= +(volume[v + s] > iso) << s;
          }
          masks[(k - z0) * row + j - y0] = m;
        }
      }
      for (let k = z0; k < z1; k++) {
        const ring = (k % RING_PLANES) * planeStride;
        const ringUp = ((k + 1) % RING_PLANES) * planeStride;
        for (let j = y0; j < y1; j++) {
          const r = (k - z0) * row + j - y0;
          const m00 = masks[r];
          const m10 = masks[r + 1];
          const m01 = masks[r + row];
          const m11 = masks[r + row + 1];
          if ((m00 | m10 | m01 | m11) === 0 || (m00 & m10 & m01 & m11) === full) continue;
          for (let i = x0; i < x1; i++) {
            const s = i - x0;
            const code = ((m00 >> s) & 3) | (((m10 >> s) & 3) << 2) | (((m01 >> s) & 3) << 4) |
              (((m11 >> s) & 3) << 6);
            if (code === 0 || code === 255) continue;
            const e0 = ring + (j * W + i) * 3;
            cellOffsets[nc] = e0;
            cellCodes[nc++] = code;
            const c0 = code & 1;
            if (c0 !== ((code >> 1) & 1)) edgeIds[e0] = addVertex(pass, positions, normals, nv++, i, j, k, 0);
            if (c0 !== ((code >> 2) & 1)) edgeIds[e0 + 1] = addVertex(pass, positions, normals, nv++, i, j, k, 1);
            if (c0 !== ((code >> 4) & 1)) edgeIds[e0 + 2] = addVertex(pass, positions, normals, nv++, i, j, k, 2);
            if (i === W - 2 || j === H - 2 || k === kEnd - 1) {
              nv = addFarFaceVertices(pass, positions, normals, nv, i, j, k, code, e0, ringUp + (j * W + i) * 3);
            }
          }
        }
      }
    }
  }
  pass.nv = nv;
  pass.nc = nc;
}

/** Vertices of a last cell's edges on the far faces x = W-1, y = H-1 and the slab's end z = kEnd. */
function addFarFaceVertices(pass, positions, normals, nv, i, j, k, code, e0, e1) {
  const { W, H } = pass;
  const edgeIds = pass.buffers.edgeIds;
  const lastI = i === W - 2;
  const lastJ = j === H - 2;
  const lastK = k === pass.kEnd - 1;
  const W3 = 3 * W;
  if (lastI && ((code >> 1) & 1) !== ((code >> 3) & 1)) edgeIds[e0 + 4] = addVertex(pass, positions, normals, nv++, i + 1, j, k, 1);
  if (lastI && ((code >> 1) & 1) !== ((code >> 5) & 1)) edgeIds[e0 + 5] = addVertex(pass, positions, normals, nv++, i + 1, j, k, 2);
  if (lastJ && ((code >> 2) & 1) !== ((code >> 3) & 1)) edgeIds[e0 + W3] = addVertex(pass, positions, normals, nv++, i, j + 1, k, 0);
  if (lastJ && ((code >> 2) & 1) !== ((code >> 6) & 1)) edgeIds[e0 + W3 + 2] = addVertex(pass, positions, normals, nv++, i, j + 1, k, 2);
  if (lastK && ((code >> 4) & 1) !== ((code >> 5) & 1)) edgeIds[e1] = addVertex(pass, positions, normals, nv++, i, j, k + 1, 0);
  if (lastK && ((code >> 4) & 1) !== ((code >> 6) & 1)) edgeIds[e1 + 1] = addVertex(pass, positions, normals, nv++, i, j, k + 1, 1);
  if (lastI && lastJ && ((code >> 3) & 1) !== ((code >> 7) & 1)) edgeIds[e0 + W3 + 5] = addVertex(pass, positions, normals, nv++, i + 1, j + 1, k, 2);
  if (lastI && lastK && ((code >> 5) & 1) !== ((code >> 7) & 1)) edgeIds[e1 + 4] = addVertex(pass, positions, normals, nv++, i + 1, j, k + 1, 1);
  if (lastJ && lastK && ((code >> 6) & 1) !== ((code >> 7) & 1)) edgeIds[e1 + W3] = addVertex(pass, positions, normals, nv++, i, j + 1, k + 1, 0);
  return nv;
}

/**
 * Write vertex `n` on the cut edge from sample (i, j, k) along `axis` (0 x, 1 y, 2 z): its world
 * position, and its unit normal along -grad f (grad f in value per world unit); returns n.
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
  const i1 = axis === 0 ? i + 1 : i;
  const j1 = axis === 1 ? j + 1 : j;
  const k1 = axis === 2 ? k + 1 : k;
  let gx, gy, gz;
  if (i > 0 && i1 < W - 1 && j > 0 && j1 < H - 1 && k > 0 && k1 < D - 1) {
    // Central differences at both ends, interpolated to the vertex; 1/(2 s) applied below.
    const ax = volume[v + 1] - volume[v - 1];
    const ay = volume[v + W] - volume[v - W];
    const az = volume[v + WH] - volume[v - WH];
    gx = (ax + t * (volume[w + 1] - volume[w - 1] - ax)) * pass.hx;
    gy = (ay + t * (volume[w + W] - volume[w - W] - ay)) * pass.hy;
    gz = (az + t * (volume[w + WH] - volume[w - WH] - az)) * pass.hz;
  } else {
    const g = pass.gradients;
    gradient(volume, W, H, D, pass.sx, pass.sy, pass.sz, i, j, k, v, g, 0);
    gradient(volume, W, H, D, pass.sx, pass.sy, pass.sz, i1, j1, k1, w, g, 3);
    gx = g[0] + t * (g[3] - g[0]);
    gy = g[1] + t * (g[4] - g[1]);
    gz = g[2] + t * (g[5] - g[2]);
  }
  const len = Math.sqrt(gx * gx + gy * gy + gz * gz);
  if (len > 0 && len < Infinity) {
    const scale = -1 / len;
    normals[p] = gx * scale;
    normals[p + 1] = gy * scale;
    normals[p + 2] = gz * scale;
  } else {
    // A flat (or non-finite) neighbourhood: the cut edge itself says which way f falls.
    const s = f1 > f0 ? -1 : 1;
    normals[p] = axis === 0 ? s : 0;
    normals[p + 1] = axis === 1 ? s : 0;
    normals[p + 2] = axis === 2 ? s : 0;
  }
  return n;
}

/** Pass 2 over the cut cells [from, to): their triangles' vertex ids; returns the new index count. */
function emitTriangles(buffers, from, to, ni, flat, wrapped, wrapFrom) {
  const { cellCodes, cellOffsets, edgeIds } = buffers;
  const counts = CASES.counts;
  let needed = ni;
  for (let c = from; c < to; c++) needed += 3 * counts[cellCodes[c]];
  if (needed > buffers.indices.length) buffers.indices = grow(buffers.indices, needed);
  const indices = buffers.indices;
  for (let c = from; c < to; c++) {
    const code = cellCodes[c];
    const e0 = cellOffsets[c];
    const offsets = e0 < wrapFrom ? flat : wrapped;
    const first = code * 16;
    const last = first + 3 * counts[code];
    for (let q = first; q < last; q += 3, ni += 3) {
      indices[ni] = edgeIds[e0 + offsets[q]];
      indices[ni + 1] = edgeIds[e0 + offsets[q + 1]];
      indices[ni + 2] = edgeIds[e0 + offsets[q + 2]];
    }
  }
  return ni;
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
