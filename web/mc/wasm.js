/**
 * Marching cubes in WebAssembly (web/mc/wasm/mc.wasm, built from web/mc/wasm/mc_index.c and mc.c by web/mc/wasm/build.sh):
 * the contract of ./mc.js, `buildIndex` and `extract`, at several times its speed.
 *
 * Same frames, conventions and output as mc.js, which stays the reference and the fallback: a
 * C-order volume `values[k][j][i]` = (z, y, x) of dims `[W, H, D]` (a Float32Array, Uint16Array
 * or Uint8Array, held in linear memory in its own type; the isovalue in its units), spacing and origin
 * in xyz order and world units; Float32 positions and unit normals (along -grad f, out of
 * `f > iso`) in world xyz, Uint32 indices counter-clockwise seen from outside. The C code is the
 * same algorithm step for step, in the same arithmetic (double, rounded to float32 at the store),
 * so the mesh is mc.js's: the same vertices in the same order, the same triangles, the same bits.
 *
 * Importing this module loads and instantiates the wasm (top-level await: `fetch` in a browser,
 * the file itself in node); an import that fails means no wasm here, and mc.js serves instead.
 *
 * Memory: one volume lives in the module's linear memory at a time, with its brick index. buildIndex
 * copies the samples in; extract copies them in again only when called with another volume or
 * index than the resident one (so alternating volumes costs a copy each switch, and the samples
 * must not change after buildIndex, as mc.js's index would not see the change either). Each
 * extraction copies its mesh out of linear memory into the grow-only buffers of `out`, plain
 * ArrayBuffers a worker can transfer.
 */
import {
  BRICK, CELL_BUCKETS, VolumeShapeError, VolumeValueError, caseTable, cellsResult, checkExtract, checkVolume, meshResult,
} from './mc.js';

export { BRICK, CELL_BUCKETS, VolumeShapeError, VolumeValueError };

/** Which engine this module is: the worker reports it with every mesh. */
export const engine = 'wasm';

async function wasmBytes(url) {
  if (url.protocol === 'file:') {
    const { readFile } = await import('node:fs/promises');
    return readFile(url);
  }
  const response = await fetch(url);
  if (!response.ok) throw new Error(`${url} answered ${response.status}`);
  return response.arrayBuffer();
}

const { instance } = await WebAssembly.instantiate(await wasmBytes(new URL('./wasm/mc.wasm', import.meta.url)), {});
const wasm = instance.exports;
new Uint8Array(wasm.memory.buffer, wasm.mc_case_table(), 256).set(caseTable.counts);
new Uint8Array(wasm.memory.buffer, wasm.mc_case_table() + 256, 256 * 16).set(caseTable.edges);
wasm.mc_init();

/** What sits in linear memory now: the volume (a Float32Array) and the index made for it. */
const resident = { volume: null, index: null };

/** A Float32Array view of linear memory (re-made after every call: memory.grow replaces the buffer). */
const f32 = (pointer, length) => new Float32Array(wasm.memory.buffer, pointer, length);

class WasmMemoryError extends RangeError {
  constructor(message) {
    super(message);
    this.name = 'WasmMemoryError';
  }
}

/** mc_volume's sample types (mc.h), by the volume's array type. */
const SAMPLE_TYPES = new Map([[Float32Array, 0], [Uint16Array, 1], [Uint8Array, 2]]);

/**
 * Copy `volume` into linear memory in its own type (room for its brick index beside it); forgets
 * the resident one.
 */
function placeVolume(volume, dims) {
  resident.volume = null;
  resident.index = null;
  const pointer = wasm.mc_volume(dims[0], dims[1], dims[2], SAMPLE_TYPES.get(volume.constructor));
  if (pointer === 0) throw new WasmMemoryError(`no room in WebAssembly memory for a ${dims.join('x')} volume`);
  new volume.constructor(wasm.memory.buffer, pointer, volume.length).set(volume);
}

/**
 * Min and max of the samples of every brick of 4^3 cells, as buildIndex in mc.js (same result),
 * computed in WebAssembly; the volume stays resident in linear memory for extract.
 *
 * Parameters
 * ----------
 * volume : Float32Array, Uint16Array or Uint8Array, length W*H*D, C-order (z, y, x)
 * dims : [W, H, D] sample counts along x, y, z
 *
 * Returns
 * -------
 * { dims, bricks: [nbx, nby, nbz], min: Float32Array, max: Float32Array, lo, hi } (see mc.js)
 *
 * Raises
 * ------
 * VolumeShapeError if the buffer does not hold W*H*D samples of those types or a dim is below 2.
 * VolumeValueError if a sample is NaN or infinite.
 * WasmMemoryError (a RangeError) if linear memory cannot grow to hold the volume.
 */
export function buildIndex(volume, dims) {
  checkVolume(volume, dims);
  const [W, H, D] = dims;
  placeVolume(volume, dims);
  const bad = wasm.mc_index();
  if (bad !== 0) {
    throw new VolumeValueError(`volume has ${bad} non-finite samples (NaN or infinite): replace them before extracting`);
  }
  const bricks = [Math.ceil((W - 1) / BRICK), Math.ceil((H - 1) / BRICK), Math.ceil((D - 1) / BRICK)];
  const n = bricks[0] * bricks[1] * bricks[2];
  const index = {
    dims: [W, H, D], bricks, min: f32(wasm.mc_brick_min(), n).slice(), max: f32(wasm.mc_brick_max(), n).slice(),
    lo: wasm.mc_range_lo(), hi: wasm.mc_range_hi(),
  };
  resident.volume = volume;
  resident.index = index;
  return index;
}

/** Make `volume` and `index` the resident pair (a copy only when they are not already). */
function ensureResident(volume, dims, index) {
  if (resident.volume === volume && resident.index === index) return;
  placeVolume(volume, dims);
  const n = index.min.length;
  f32(wasm.mc_brick_min(), n).set(index.min);
  f32(wasm.mc_brick_max(), n).set(index.max);
  resident.volume = volume;
  resident.index = index;
}

const bits = new Int32Array(1);
const asFloat = new Float32Array(bits.buffer);

/** The largest float32 <= x: float compares against it agree with double compares against x. */
function floatAtOrBelow(x) {
  asFloat[0] = x;
  if (asFloat[0] <= x) return asFloat[0];
  if (asFloat[0] === 0) bits[0] = 0x80000001 | 0; // the negative float nearest zero
  else bits[0] += asFloat[0] > 0 ? -1 : 1;
  return asFloat[0];
}

function grow(array, needed) {
  if (array.length >= needed) return array;
  return new array.constructor(Math.max(needed, 2 * array.length, 1024));
}

/**
 * Extract the isosurface `f = iso` as an indexed triangle mesh in world coordinates: extract in
 * mc.js, computed in WebAssembly; same parameters, result and errors.
 *
 * Parameters
 * ----------
 * volume, dims, spacing, origin, iso, index, out, slab : as extract in mc.js (`index`
 *   from this module's buildIndex or from mc.js's, for this volume).
 *
 * Returns
 * -------
 * { positions: Float32Array (3n, world xyz), normals: Float32Array (3n, unit, along -grad f),
 *   indices: Uint32Array (3m, counter-clockwise seen from outside), vertexCount: n, triangleCount: m,
 *   buffers }: views of `buffers` (plain, transferable ArrayBuffers), valid until the next
 *   extraction into the same `out`.
 *
 * Raises
 * ------
 * VolumeShapeError if the volume, dims, spacing, index or slab disagree.
 * WasmMemoryError (a RangeError) if linear memory cannot grow to hold the mesh.
 */
export function extract(volume, dims, spacing, origin, iso, index, out, slab) {
  const [kStart, kEnd] = checkExtract(volume, dims, spacing, origin, index, slab);
  const result = out || {};
  const buffers = result.buffers ||
    { positions: new Float32Array(0), normals: new Float32Array(0), indices: new Uint32Array(0) };
  result.buffers = buffers;
  let nv = 0;
  let ni = 0;
  if (iso < index.hi && iso >= index.lo && kEnd > kStart) {
    ensureResident(volume, dims, index);
    const status = wasm.mc_extract(iso, floatAtOrBelow(iso), spacing[0], spacing[1], spacing[2],
      origin[0], origin[1], origin[2], kStart, kEnd);
    if (status !== 0) throw new WasmMemoryError(`no room in WebAssembly memory for the mesh of isovalue ${iso}`);
    nv = wasm.mc_vertex_count();
    ni = wasm.mc_index_count();
    buffers.positions = grow(buffers.positions, 3 * nv);
    buffers.normals = grow(buffers.normals, 3 * nv);
    buffers.positions.set(f32(wasm.mc_positions(), 3 * nv));
    buffers.normals.set(f32(wasm.mc_normals(), 3 * nv));
    buffers.indices = grow(buffers.indices, ni);
    buffers.indices.set(new Uint32Array(wasm.memory.buffer, wasm.mc_indices(), ni));
  }
  return meshResult(result, buffers, nv, ni);
}

/**
 * The cut cells of the isosurface `f = iso` by triangle count, for the GPU: extractCells in
 * mc.js, computed in WebAssembly; same parameters, result (the same lists) and errors.
 *
 * Raises
 * ------
 * VolumeShapeError as mc.js; WasmMemoryError (a RangeError) if linear memory cannot grow.
 */
export function extractCells(volume, dims, iso, index, out, slab, options) {
  const [kStart, kEnd] = checkExtract(volume, dims, [1, 1, 1], [0, 0, 0], index, slab, options);
  const result = out || {};
  result.buffers = result.buffers || {};
  const counts = new Int32Array(CELL_BUCKETS);
  if (iso < index.hi && iso >= index.lo && kEnd > kStart) {
    ensureResident(volume, dims, index);
    if (wasm.mc_cells(floatAtOrBelow(iso), kStart, kEnd, options?.sampleBase ?? 0) !== 0) {
      throw new WasmMemoryError(`no room in WebAssembly memory for the cells of isovalue ${iso}`);
    }
    for (let t = 0; t < CELL_BUCKETS; t++) counts[t] = wasm.mc_bucket_count(t);
  }
  const buffer = () => wasm.memory.buffer;
  return cellsResult(result, counts, (t) => new Uint32Array(buffer(), wasm.mc_bucket_cells(t), counts[t]),
    (t) => new Uint8Array(buffer(), wasm.mc_bucket_cases(t), counts[t]));
}
