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

/** Throws VolumeShapeError unless `volume` is a Float32Array of W*H*D samples, each dim >= 2. */
export function checkVolume(volume, dims) {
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
  const plane = nby * nbx;
  const min = new Float32Array(nbz * plane).fill(Infinity);
  const max = new Float32Array(nbz * plane).fill(-Infinity);
  // Per sample row, the min/max of each brick's x span; then folded into every brick whose y and z
  // spans hold the row (rows on a brick boundary belong to two bricks along each axis).
  // Math.min/max are branch-free (noisy data would mispredict compares) and carry NaN through.
  const rowMin = new Float32Array(nbx);
  const rowMax = new Float32Array(nbx);
  for (let k = 0; k < D; k++) {
    const bz1 = Math.min((k / BRICK) | 0, nbz - 1);
    const bz0 = k % BRICK === 0 && k > 0 ? bz1 - 1 : bz1;
    for (let j = 0; j < H; j++) {
      const v0 = (k * H + j) * W;
      for (let bx = 0; bx < nbx; bx++) {
        const end = v0 + Math.min(BRICK * bx + BRICK, W - 1);
        let lo = volume[v0 + BRICK * bx];
        let hi = lo;
        for (let v = v0 + BRICK * bx + 1; v <= end; v++) {
          const f = volume[v];
          lo = Math.min(lo, f);
          hi = Math.max(hi, f);
        }
        rowMin[bx] = lo;
        rowMax[bx] = hi;
      }
      const by1 = Math.min((j / BRICK) | 0, nby - 1);
      const by0 = j % BRICK === 0 && j > 0 ? by1 - 1 : by1;
      for (let bz = bz0; bz <= bz1; bz++) {
        for (let by = by0; by <= by1; by++) {
          const b0 = (bz * nby + by) * nbx;
          for (let bx = 0; bx < nbx; bx++) {
            min[b0 + bx] = Math.min(min[b0 + bx], rowMin[bx]);
            max[b0 + bx] = Math.max(max[b0 + bx], rowMax[bx]);
          }
        }
      }
    }
  }
  let lo = Infinity;
  let hi = -Infinity;
  for (let b = 0; b < min.length; b++) {
    lo = Math.min(lo, min[b]);
    hi = Math.max(hi, max[b]);
  }
  if (!(Number.isFinite(lo) && Number.isFinite(hi))) {
    let bad = 0;
    for (let v = 0; v < volume.length; v++) if (!Number.isFinite(volume[v])) bad++;
    throw new VolumeValueError(`volume has ${bad} non-finite samples (NaN or infinite): replace them before extracting`);
  }
  return { dims: [W, H, D], bricks: [nbx, nby, nbz], min, max, lo, hi };
}

// ---------------------------------------------------------------------------------------------
// Extraction
//
// One pass over the cut bricks, in descending (z, y, x) order of bricks and of cells in a brick:
// when a cell is reached, every cell that owns one of its edges (the owner of an edge is the cell
// at its corner 0, which lies at a larger or equal i, j and k) has been visited, so the cell makes
// the vertices of the three edges at its corner 0 and writes its triangles at once. No list of cut
// cells, no second pass.
//
// The sign pass writes one bit per sample into the nibbles of a row word: sample x0 + s of row
// (j, k) at bit 4 s. OR-ing the words of rows (j, k), (j + 1, k), (j, k + 1), (j + 1, k + 1) shifted
// by 0, 1, 2, 3 puts the 8 corners of cell x0 + s in byte s of that word: `(word >>> 4 s) & 255` is
// the cell's code in the "nibble" corner order p = 4 dx + dy + 2 dz (the case table is relabelled
// once to match), two operations per cell instead of fourteen.

// z planes of vertex ids kept at once (a power of two: plane k lives at ring slot k & (RING - 1)).
// A brick layer reads its 5 sample planes; the top one was written by the layer above.
const RING_PLANES = 8;
// Upper bounds of what one brick adds: a vertex per edge of its (BRICK + 1)^3 samples, 5
// triangles per cell.
const BRICK_VERTICES = 3 * (BRICK + 1) ** 3;
const BRICK_INDICES = 15 * BRICK ** 3;
const ROW = BRICK + 1; // sample rows per brick side

// Nibble order p = 4 dx + dy + 2 dz to the table's corner order c = dx + 2 dy + 4 dz.
const NIBBLE_CORNER = new Uint8Array(8);
for (let c = 0; c < 8; c++) NIBBLE_CORNER[4 * (c & 1) + ((c >> 1) & 1) + 2 * ((c >> 2) & 1)] = c;
/** For a nibble-order code, the table's code. */
const TABLE_CODE = new Uint8Array(256);
for (let p = 0; p < 256; p++) {
  for (let b = 0; b < 8; b++) if ((p >> b) & 1) TABLE_CODE[p] |= 1 << NIBBLE_CORNER[b];
}
/** For a nibble-order code, 3 x its triangle count. */
const CORNER_COUNT = new Uint8Array(256);
for (let p = 0; p < 256; p++) CORNER_COUNT[p] = 3 * CASES.counts[TABLE_CODE[p]];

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
 * The checks `extract` makes of its arguments (shared by the wasm engine, web/mc-wasm.js).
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
 * volume : Float32Array, length W*H*D, C-order (z, y, x)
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
  const planeStride = 3 * W * H;
  const ringLength = RING_PLANES * planeStride;
  buffers.edgeIds = grow(buffers.edgeIds, ringLength);
  const cached = buffers.caseOffsets;
  if (!cached || cached.W !== W || cached.planeStride !== planeStride) {
    buffers.caseOffsets = caseOffsets(W, planeStride, ringLength);
  }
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
 * and cells highest (k, j, i) first), so web/mc-wasm.js gives the same lists.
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
          const code = TABLE_CODE[(cellWords[4 * lk + lj] >>> (4 * li)) & 255];
          const t = CASES.counts[code] - 1;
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
      const e = CASES.edges[TABLE_CODE[p] * 16 + q];
      const c = EDGE_OWNER[e];
      const inPlane = (((c >> 1) & 1) * W + (c & 1)) * 3 + EDGE_AXIS[e];
      const up = (c >> 2) & 1;
      offsets[p * 16 + q] = inPlane + up * planeStride;
      offsets[4096 + p * 16 + q] = inPlane + up * (planeStride - ringLength);
    }
  }
  return { W, planeStride, offsets };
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
function extractBricks(pass, index, buffers, kStart, kEnd) {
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

// A brick in an Int32Array (brickAt): its numbers along x, y, z, the sample ranges of its cells
// [x0, x1] x [y0, y1] x [z0, z1], and the C-order index of its first sample.
const [BOX_BX, BOX_BY, BOX_BZ, BOX_X0, BOX_X1, BOX_Y0, BOX_Y1, BOX_Z0, BOX_Z1, BOX_V, BOX_LENGTH] = Array.from({ length: 11 }, (_, i) => i);

/**
 * The bricks of cell layers [kStart, kEnd) that `iso` cuts (min <= iso < max), highest (bz, by,
 * bx) first (the order brickCutCells needs), into buffers.cutList; returns their count.
 */
function listCutBricks(index, iso, kStart, kEnd, buffers) {
  const [nbx, nby, nbz] = index.bricks;
  if (buffers.cutList.length < nbx * nby * nbz) buffers.cutList = new Int32Array(nbx * nby * nbz);
  const list = buffers.cutList;
  const { min, max } = index;
  let n = 0;
  for (let bz = Math.ceil(kEnd / BRICK) - 1; bz >= kStart / BRICK; bz--) {
    for (let b = (bz + 1) * nby * nbx - 1; b >= bz * nby * nbx; b--) {
      list[n] = b;
      n += (max[b] > iso && min[b] <= iso) ? 1 : 0;
    }
  }
  return n;
}

/** Brick number `b` of the index's volume (dims W x H), its cells cut off at layer kEnd, into `box`. */
function brickAt(b, index, W, H, kEnd, box) {
  const [nbx, nby] = index.bricks;
  const bx = b % nbx;
  const by = Math.floor(b / nbx) % nby;
  const bz = Math.floor(b / (nbx * nby));
  box[BOX_BX] = bx;
  box[BOX_BY] = by;
  box[BOX_BZ] = bz;
  box[BOX_X0] = BRICK * bx;
  box[BOX_X1] = Math.min(BRICK * bx + BRICK, W - 1);
  box[BOX_Y0] = BRICK * by;
  box[BOX_Y1] = Math.min(BRICK * by + BRICK, H - 1);
  box[BOX_Z0] = BRICK * bz;
  box[BOX_Z1] = Math.min(BRICK * bz + BRICK, kEnd);
  box[BOX_V] = (BRICK * bz * H + BRICK * by) * W + BRICK * bx;
}

/**
 * Room in `buffers` for the sign words shared between neighbouring bricks, cleared: the
 * bottom-plane words of the last cut brick of each (bx, by) column, with its bz; the front-row
 * words of the last cut brick of each bx, with its bz * nby + by.
 */
function prepareNeighbours(buffers, nbx, nby) {
  if (buffers.aboveStamp.length < nbx * nby) {
    buffers.aboveStamp = new Int32Array(nbx * nby);
    buffers.aboveRows = new Int32Array(nbx * nby * ROW);
  }
  if (buffers.behindStamp.length < nbx) {
    buffers.behindStamp = new Int32Array(nbx);
    buffers.behindRows = new Int32Array(nbx * ROW);
  }
  buffers.aboveStamp.fill(-1);
  buffers.behindStamp.fill(-1);
}

/**
 * Steps (1) and (2) of the cut brick in buffers.box (brickAt; see extractBricks): the sign words of its sample rows into
 * buffers.rowBits, its cell rows' corner words into buffers.cellWords, and its cut cells as bits
 * into buffers.cut: [0] for cell layers 0 and 1 (bit 16 (lk & 1) + 4 lj + li), [1] for 2 and 3.
 * Bricks must come in extractBricks' descending order (the words of the bricks above and behind
 * are reused).
 */
function brickCutCells(volume, W, WH, iso, buffers, nbx, nby) {
  const { rowBits, cellWords, aboveStamp, aboveRows, behindStamp, behindRows, box } = buffers;
  const bx = box[BOX_BX], by = box[BOX_BY], bz = box[BOX_BZ], y0 = box[BOX_Y0], y1 = box[BOX_Y1], z0 = box[BOX_Z0], z1 = box[BOX_Z1];
  const span = box[BOX_X1] - box[BOX_X0];
  const vBrick = box[BOX_V];
  // (1) Sign words of the brick's (z1 - z0 + 1) x (y1 - y0 + 1) sample rows. Its top plane is
  // the bottom plane of the brick above, its back rows the front rows of the brick behind:
  // where those were cut (visited just before, in descending order), their words are reused.
  const column = by * nbx + bx;
  const fromAbove = z1 === z0 + BRICK && aboveStamp[column] === bz + 1;
  const fromBehind = y1 === y0 + BRICK && behindStamp[bx] === bz * nby + by + 1;
  for (let lk = 0; lk <= z1 - z0; lk++) {
    if (lk === BRICK && fromAbove) {
      for (let lj = 0; lj <= BRICK; lj++) rowBits[BRICK * ROW + lj] = aboveRows[column * ROW + lj];
      continue;
    }
    for (let lj = 0; lj <= y1 - y0; lj++) {
      if (lj === BRICK && fromBehind) {
        rowBits[lk * ROW + BRICK] = behindRows[bx * ROW + lk];
        continue;
      }
      const v = vBrick + lk * WH + lj * W;
      let bits;
      if (span === BRICK) {
        // Booleans in bitwise operators compile to set-on-compare; a ?: would branch, and
        // noisy samples near the surface mispredict half the time.
        bits = (volume[v] > iso) | ((volume[v + 1] > iso) << 4) | ((volume[v + 2] > iso) << 8) |
          ((volume[v + 3] > iso) << 12) | ((volume[v + 4] > iso) << 16);
      } else {
        bits = 0;
        for (let s = 0; s <= span; s++) bits |= (volume[v + s] > iso) << (4 * s);
      }
      rowBits[lk * ROW + lj] = bits;
    }
  }
  aboveStamp[column] = bz;
  for (let lj = 0; lj <= y1 - y0; lj++) aboveRows[column * ROW + lj] = rowBits[lj];
  behindStamp[bx] = bz * nby + by;
  for (let lk = 0; lk <= z1 - z0; lk++) behindRows[bx * ROW + lk] = rowBits[lk * ROW];
  // (2) Cut cells: a cell is cut unless its 8 corners (nibbles s and s + 1) agree.
  const cellMask = (1 << (4 * span)) - 1;
  let low = 0; // cut bits of cell layers 0, 1: bit 16 (lk & 1) + 4 lj + li
  let high = 0; // ... of layers 2, 3
  for (let lk = 0; lk < z1 - z0; lk++) {
    for (let lj = 0; lj < y1 - y0; lj++) {
      const r = lk * ROW + lj;
      const word = rowBits[r] | (rowBits[r + 1] << 1) | (rowBits[r + ROW] << 2) | (rowBits[r + ROW + 1] << 3);
      cellWords[4 * lk + lj] = word;
      let any = word | (word >>> 1);
      any = (any | (any >>> 2)) & 0x11111;
      let all = word & (word >>> 1);
      all = all & (all >>> 2) & 0x11111;
      const cut = (any | (any >>> 4)) & ~(all & (all >>> 4)) & cellMask & 0x1111;
      const bits4 = (cut | (cut >>> 3) | (cut >>> 6) | (cut >>> 9)) & 0xF;
      if (lk < 2) low |= bits4 << (16 * lk + 4 * lj);
      else high |= bits4 << (16 * (lk - 2) + 4 * lj);
    }
  }
  buffers.cut[0] = low;
  buffers.cut[1] = high;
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
