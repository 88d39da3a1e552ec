/**
 * Module Web Worker: marching cubes off the page's thread, in WebAssembly (./wasm.js) where the
 * browser runs it, else in plain JavaScript (./mc.js); both give the same mesh.
 *
 * Start it with `new Worker('/web/mc/worker.js', { type: 'module' })`. Messages:
 *
 *   page -> worker  {type: 'volume', data: Float32Array|Uint16Array|Uint8Array, dims: [W, H, D],
 *                    spacing: [sx, sy, sz], origin: [ox, oy, oz], scale?, offset?, downsample?}
 *       The volume, C-order (z, y, x), dims/spacing/origin in xyz order and world units (transfer
 *       `data.buffer`: the worker keeps it); value = offset + scale * sample (default 1 and 0: the
 *       engines extract the samples as they are, every isovalue mapped to their units). Builds the
 *       brick index once; a later 'volume' replaces the volume. Optional `downsample: f` (2, 4,
 *       ...): the worker keeps and extracts the coarse level of factor f instead (coarse.js), as
 *       the page's level while the slider moves. Optional `slab: [kStart, kEnd]`: extract only the cell layers k in
 *       [kStart, kEnd) of this volume (kStart a multiple of 4; see extract() in mc.js), as the
 *       workers of a MeshPool (pool.js) do; optional `sampleBase`: the samples before this
 *       volume's first in the page's whole volume (a slab's offset, for cut cells).
 *   worker -> page  {type: 'ready', indexMs, downsampleMs, dims, spacing, origin, range: [min, max], engine}
 *       indexMs: time to build the index in ms (downsampleMs: to make the coarse level); dims,
 *       spacing, origin: of the volume it extracts; range: its smallest and largest value;
 *       engine: 'wasm' (wasm.js) or 'js' (mc.js), whichever extracts; with 'js', engineNote says
 *       why the wasm engine did not load.
 *
 *   page -> worker  {type: 'extract', iso: number, id}
 *   worker -> page  {type: 'mesh', id, iso, positions: Float32Array (3n, world xyz),
 *                    normals: Float32Array (3n, unit, along -grad f, out of f > iso),
 *                    indices: Uint32Array (3m, counter-clockwise seen from outside),
 *                    vertexCount: n, triangleCount: m, ms, engine}
 *
 *   page -> worker  {type: 'extract', iso: number, id, cells: true}
 *   worker -> page  {type: 'mesh', id, iso, cells: Uint32Array (n), cases: Uint8Array (n),
 *                    counts: [5 numbers], cellCount: n, triangleCount: m, vertexCount: 0, ms, engine}
 *       Only the cut cells, by triangle count (extractCells in mc.js; cells count the samples
 *       from sampleBase), for a page that makes the triangles on the GPU.
 *       The arrays are views from offset 0 of the worker's own output buffers, which are
 *       transferred, not copied (`array.buffer` may be longer than the view); ms is the extraction
 *       time in milliseconds. Requests are answered one by one, in order.
 *
 *   page -> worker  {type: 'recycle', positions, normals, indices, cells, cases}   (or {type: 'recycle', parts: [m]})
 *       Optional, no reply: hands a mesh's arrays back once the page is done with them (uploaded to
 *       the GPU), transferring their buffers, so the next extraction writes into them instead of
 *       into freshly allocated memory (any of the arrays may be left out).
 *
 *   page -> worker  {type: 'downsample', data, dims, spacing, origin, scale?, offset?, factor}
 *   worker -> page  {type: 'downsampled', data, dims, spacing, origin, scale, offset, factor, ms}
 *       The level of factor `factor` of a volume (coarse.js's downsample), its samples
 *       transferred; the worker keeps nothing (the page's level for a volume over the GPU's limits).
 *
 *   worker -> page  {type: 'error', id, message, name}
 *       A message the worker could not serve (an 'extract' before any 'volume', a volume whose
 *       buffer does not fit its dims, an unknown type); id is the request's id where it had one.
 */
import * as jsEngine from './mc.js';
import { downsample } from './coarse.js';
import { toSamples } from './volume.js';

/**
 * The engine: wasm.js (its import instantiates the wasm, and fails where WebAssembly or the
 * .wasm file is missing), else mc.js. Messages wait for it in order.
 */
let mc = jsEngine;
let engine = 'js';
let engineNote;
const loaded = (typeof WebAssembly === 'object' ? import('./wasm.js') : Promise.reject(new Error('no WebAssembly')))
  .then((m) => { mc = m; engine = 'wasm'; }, (error) => { engineNote = `wasm engine unavailable: ${error.message ?? error}`; });

let volume = null; // {data, dims, spacing, origin, scale, offset, index, ...}
let mesh; // the last extraction's result; its buffers are replaced after each reply
/** A mesh's arrays by name, and their types. */
const ARRAYS = {
  positions: Float32Array, normals: Float32Array, indices: Uint32Array, cells: Uint32Array, cases: Uint8Array,
};
let cellsOut; // the last extractCells result; its buffers.all arrays are replaced after each reply
let cellsSent = null; // {cells, cases} lengths of the cell arrays last transferred
let spare = {}; // arrays handed back by the page, by name, for the next extractions
let sentSizes = null; // {name: length} of the output buffers last transferred to the page

/**
 * Extractions (meshes and cut cells) of a small made-up volume (a rippled ball in a 40^3 box)
 * when the worker starts, while the page is still fetching its volume: the engine compiles the
 * hot loops before the first real request, which would otherwise take several times as long as
 * the ones after it.
 */
function warmUp() {
  const n = 40;
  const field = new Float32Array(n * n * n);
  for (let k = 0, v = 0; k < n; k++) {
    for (let j = 0; j < n; j++) {
      for (let i = 0; i < n; i++, v++) {
        const x = i / (n - 1) - 0.5;
        const y = j / (n - 1) - 0.5;
        const z = k / (n - 1) - 0.5;
        field[v] = 0.4 - Math.sqrt(x * x + y * y + z * z) + 0.05 * Math.sin(40 * x + 13 * y) * Math.cos(29 * z);
      }
    }
  }
  const dims = [n, n, n];
  const index = mc.buildIndex(field, dims);
  let out;
  // Some of the isovalues cut the volume's border, so the border bricks' path is compiled too.
  const isovalues = [-0.15, 0, 0.05, 0.1];
  let cells;
  for (let r = 0; r < WARM_UP_ROUNDS; r++) {
    out = mc.extract(field, dims, [1, 1, 1], [0, 0, 0], isovalues[r % 4], index, out);
    cells = mc.extractCells(field, dims, isovalues[r % 4], index, cells);
  }
}
const WARM_UP_ROUNDS = 12;

function fail(id, error) {
  self.postMessage({ type: 'error', id, message: error.message ?? String(error), name: error.name ?? 'Error' });
}

function onVolume(m) {
  const tDown = performance.now();
  const v = m.downsample > 1 ? downsample(m, m.downsample) : m;
  const t0 = performance.now();
  const index = mc.buildIndex(v.data, v.dims);
  const indexMs = performance.now() - t0;
  const scale = m.scale ?? 1;
  const offset = m.offset ?? 0;
  volume = { data: v.data, dims: [...v.dims], spacing: [...v.spacing], origin: [...v.origin], scale, offset, index,
    slab: m.slab ? [...m.slab] : undefined, sampleBase: m.sampleBase ?? 0 };
  mesh = undefined;
  sentSizes = null;
  cellsOut = undefined;
  cellsSent = null;
  self.postMessage({
    type: 'ready', indexMs, downsampleMs: t0 - tDown, dims: volume.dims, spacing: volume.spacing, origin: volume.origin,
    range: [offset + scale * index.lo, offset + scale * index.hi], engine, engineNote,
  });
}

function onDownsample(m) {
  const t0 = performance.now();
  const level = downsample(m, m.factor);
  self.postMessage({ type: 'downsampled', id: m.id, ...level, ms: performance.now() - t0 }, [level.data.buffer]);
}

function onExtract(m) {
  if (!volume) throw new Error("no volume yet: send {type: 'volume', ...} before 'extract'");
  if (m.cells) {
    onExtractCells(m);
    return;
  }
  const v = volume;
  if (sentSizes) {
    replaceSentBuffers(mesh.buffers, sentSizes);
    sentSizes = null;
  }
  const t0 = performance.now();
  mesh = mc.extract(v.data, v.dims, v.spacing, v.origin, toSamples(v, m.iso), v.index, mesh, v.slab);
  const ms = performance.now() - t0;
  const { positions, normals, indices } = mesh;
  const b = mesh.buffers;
  const names = ['positions', 'normals', 'indices'];
  self.postMessage({
    type: 'mesh', id: m.id, iso: m.iso, positions, normals, indices,
    vertexCount: mesh.vertexCount, triangleCount: mesh.triangleCount, ms, engine,
  }, names.map((name) => b[name].buffer));
  sentSizes = Object.fromEntries(names.map((name) => [name, b[name].length]));
}

function onExtractCells(m) {
  const v = volume;
  if (cellsSent) {
    replaceSentBuffers(cellsOut.buffers.all, cellsSent);
    cellsSent = null;
  }
  const t0 = performance.now();
  cellsOut = mc.extractCells(v.data, v.dims, toSamples(v, m.iso), v.index, cellsOut, v.slab, { sampleBase: v.sampleBase });
  const ms = performance.now() - t0;
  const all = cellsOut.buffers.all;
  self.postMessage({
    type: 'mesh', id: m.id, iso: m.iso, cells: cellsOut.cells, cases: cellsOut.cases, counts: Array.from(cellsOut.counts),
    cellCount: cellsOut.cellCount, triangleCount: cellsOut.triangleCount, vertexCount: 0, ms, engine,
  }, [all.cells.buffer, all.cases.buffer]);
  cellsSent = { cells: all.cells.length, cases: all.cases.length };
}

/**
 * Output buffers in `b` for the next extraction in place of the ones sent (`sizes`: their
 * lengths by name): the page's spares where it handed some back, or new ones as large as the last (the system allocates them lazily, so only
 * the pages written cost).
 */
function replaceSentBuffers(b, sizes) {
  for (const [name, length] of Object.entries(sizes)) {
    b[name] = spare[name] || new ARRAYS[name](length);
    delete spare[name];
  }
}

function onRecycle(m) {
  const part = m.parts ? m.parts[0] : m;
  if (!part) return;
  for (const [name, type] of Object.entries(ARRAYS)) {
    const a = part[name];
    if (a instanceof type && a.buffer.byteLength > 0) spare[name] = new type(a.buffer); // the view's whole buffer
  }
}

function onMessage(m) {
  try {
    if (m && m.type === 'volume') onVolume(m);
    else if (m && m.type === 'extract') onExtract(m);
    else if (m && m.type === 'recycle') onRecycle(m);
    else if (m && m.type === 'downsample') onDownsample(m);
    else throw new Error(`unknown message type ${m && m.type}`);
  } catch (error) {
    fail(m && m.id, error);
  }
}

// Messages that come while the engine loads are served, in order, once it has.
let queue = loaded.then(warmUp).catch(() => {}); // a failed warm-up leaves the engine as it is
self.onmessage = (event) => {
  queue = queue.then(() => onMessage(event.data));
};
