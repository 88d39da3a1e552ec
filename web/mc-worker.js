/**
 * Module Web Worker: marching cubes (./mc.js) off the page's thread.
 *
 * Start it with `new Worker('/web/mc-worker.js', { type: 'module' })`. Messages:
 *
 *   page -> worker  {type: 'volume', data: Float32Array, dims: [W, H, D], spacing: [sx, sy, sz],
 *                    origin: [ox, oy, oz]}
 *       The volume, C-order (z, y, x), dims/spacing/origin in xyz order and world units (transfer
 *       `data.buffer`: the worker keeps it). Builds the brick index once; a later 'volume' replaces
 *       the volume. Optional `slab: [kStart, kEnd]`: extract only the cell layers k in
 *       [kStart, kEnd) of this volume (kStart a multiple of 4; see extract() in mc.js), as the
 *       workers of a MeshPool (mc-pool.js) do.
 *   worker -> page  {type: 'ready', indexMs, dims, range: [min, max]}
 *       indexMs: time to build the index in ms; range: the volume's smallest and largest sample.
 *
 *   page -> worker  {type: 'extract', iso: number, id}
 *   worker -> page  {type: 'mesh', id, iso, positions: Float32Array (3n, world xyz),
 *                    normals: Float32Array (3n, unit, along -grad f, out of f > iso),
 *                    indices: Uint32Array (3m, counter-clockwise seen from outside),
 *                    vertexCount: n, triangleCount: m, ms}
 *       The arrays are fresh copies whose buffers are transferred (the worker keeps its own
 *       grow-only buffers for the next request); ms is the extraction time in milliseconds, copies
 *       excluded. Requests are answered one by one, in order.
 *
 *   worker -> page  {type: 'error', id, message, name}
 *       A message the worker could not serve (an 'extract' before any 'volume', a volume whose
 *       buffer does not fit its dims, an unknown type); id is the request's id where it had one.
 */
import { buildIndex, extract } from './mc.js';

let volume = null; // {data, dims, spacing, origin, index}
let mesh; // the last extraction's buffers, reused by the next

function fail(id, error) {
  self.postMessage({ type: 'error', id, message: error.message ?? String(error), name: error.name ?? 'Error' });
}

function onVolume(m) {
  const t0 = performance.now();
  const index = buildIndex(m.data, m.dims);
  const indexMs = performance.now() - t0;
  volume = { data: m.data, dims: [...m.dims], spacing: [...m.spacing], origin: [...m.origin], index,
    slab: m.slab ? [...m.slab] : undefined };
  mesh = undefined;
  self.postMessage({ type: 'ready', indexMs, dims: volume.dims, range: [index.lo, index.hi] });
}

function onExtract(m) {
  if (!volume) throw new Error("no volume yet: send {type: 'volume', ...} before 'extract'");
  const v = volume;
  const t0 = performance.now();
  mesh = extract(v.data, v.dims, v.spacing, v.origin, m.iso, v.index, mesh, v.slab);
  const ms = performance.now() - t0;
  const positions = mesh.positions.slice();
  const normals = mesh.normals.slice();
  const indices = mesh.indices.slice();
  self.postMessage({
    type: 'mesh', id: m.id, iso: m.iso, positions, normals, indices,
    vertexCount: mesh.vertexCount, triangleCount: mesh.triangleCount, ms,
  }, [positions.buffer, normals.buffer, indices.buffer]);
}

self.onmessage = (event) => {
  const m = event.data;
  try {
    if (m && m.type === 'volume') onVolume(m);
    else if (m && m.type === 'extract') onExtract(m);
    else throw new Error(`unknown message type ${m && m.type}`);
  } catch (error) {
    fail(m && m.id, error);
  }
};
