/**
 * MeshPool: marching cubes split over several module workers by z slabs, behind the message
 * interface of one worker running worker.js. The page switches with one line:
 *
 *   const worker = new MeshPool('/web/mc/worker.js');   // instead of new Worker(..., {type: 'module'})
 *
 * Messages are those of worker.js:
 *
 *   page -> pool  {type: 'volume', data, dims: [W, H, D], spacing, origin, scale?, offset?}
 *       Cut into z slabs of cell layers (starting on brick layers), one per worker. Each worker
 *       gets a copy of its slab's samples only, with BRICK planes below it and one above (so its
 *       gradients are central differences, as in the whole volume): the volume is copied once in
 *       all, `data` itself is left as it was (a transfer list is accepted and ignored).
 *   pool -> page  {type: 'ready', indexMs, dims, range: [min, max], workers, engine, engineNote}
 *       When every slab's worker is ready. indexMs: the slowest worker's index time (they build in
 *       parallel); range: the whole volume's; workers: how many slabs serve this volume; engine:
 *       the workers' engine ('wasm' or 'js', see worker.js; 'mixed' if they differ) and
 *       engineNote the first worker's note on why wasm did not load (undefined with 'wasm').
 *
 *   page -> pool  {type: 'extract', iso, id, cells?}
 *   pool -> page  {type: 'mesh', id, iso, parts, positions, normals, indices, vertexCount,
 *                  triangleCount, ms, workerMs, engine}
 *       parts: each slab's mesh as its worker sent it, {positions, normals, indices, vertexCount,
 *       triangleCount}, or with `cells` {cells, cases, counts, cellCount, triangleCount} (each
 *       slab's cells count the samples of the whole volume: the pool gives each worker its slab's
 *       `sampleBase`, see worker.js), from the lowest z, each part's indices counting its own vertices (a page
 *       can upload the parts as they are and draw each with its attributes offset to its first
 *       vertex: no copy on the page's thread). positions / normals / indices: the parts merged
 *       into one mesh (world xyz, normals along -grad f, counter-clockwise seen from outside),
 *       each part's indices offset by the vertices before it; built on first access only.
 *       The vertices on a seam plane between two slabs appear twice (once per slab, same position
 *       up to the last bit and same normal), so the mesh is watertight in space but not
 *       topologically across a seam; triangle count, area and volume equal the single worker's.
 *       ms: from posting the request to the reply (what a page waits); workerMs: each slab's
 *       extraction time; engine: as in 'ready', from the slabs' replies. Requests are answered
 *       one by one, in order.
 *
 *   page -> pool  {type: 'recycle', parts}
 *       Optional, no reply: hands a reply's parts back (buffers transferred) once the page is done
 *       with them; each goes back to its slab's worker (see 'recycle' in worker.js).
 *
 *   pool -> page  {type: 'error', id, message, name}
 *       The first error any slab's worker answered for that request (or a request before any
 *       volume).
 *
 * `pool.slabs = [[kStart, kEnd], ...]` (brick-aligned, covering [0, D - 1], at most `size`) sets
 * the slabs of the volumes posted after it in place of zSlabs' equal extents (null: zSlabs again);
 * posting a volume they do not fit throws a RangeError.
 *
 * `onmessage`, `onerror`, addEventListener / removeEventListener('message' | 'error') and
 * terminate() behave as on a Worker. Workers that fail to load raise 'error' on the pool.
 */

/** The arrays a mesh reply of worker.js may carry (see its 'mesh' and 'recycle' messages). */
const MESH_ARRAYS = ['positions', 'normals', 'indices', 'cells', 'cases'];

/**
 * The buffers of the arrays of meshes (worker replies or a pool reply's parts) worth
 * transferring back with 'recycle': the non-empty ones.
 */
export function meshBuffers(parts) {
  return parts.flatMap((m) => MESH_ARRAYS.filter((name) => m[name]?.buffer.byteLength > 0).map((name) => m[name].buffer));
}

/** Cells per brick side of mc.js (slabs start on brick layers). */
const BRICK = 4;
/** At most this many workers, whatever the machine reports. */
export const MAX_WORKERS = 8;
/** Fewest cell layers worth a slab of their own. */
const MIN_SLAB_LAYERS = 4 * BRICK;

/**
 * Cell-layer slabs [kStart, kEnd) splitting the D - 1 layers of a volume into at most `count`
 * slabs of at least MIN_SLAB_LAYERS layers, each kStart a multiple of BRICK.
 *
 * Parameters
 * ----------
 * D : number of samples along z
 * count : wanted number of slabs (>= 1)
 *
 * Returns
 * -------
 * Array of [kStart, kEnd], ascending, covering [0, D - 1].
 */
export function zSlabs(D, count) {
  const layers = D - 1;
  const n = Math.max(1, Math.min(count, Math.floor(layers / MIN_SLAB_LAYERS)));
  const cuts = [0];
  for (let p = 1; p < n; p++) {
    const k = BRICK * Math.round((layers * p) / n / BRICK);
    if (k > cuts[cuts.length - 1] && k < layers) cuts.push(k);
  }
  cuts.push(layers);
  return cuts.slice(0, -1).map((k, p) => [k, cuts[p + 1]]);
}

/**
 * `slabs` as given, if they are cell-layer slabs [kStart, kEnd) covering [0, D - 1] in order, each
 * kStart a multiple of BRICK, at most `count` of them.
 *
 * Raises
 * ------
 * RangeError otherwise.
 */
function checkedSlabs(slabs, D, count) {
  const ok = slabs.length >= 1 && slabs.length <= count && slabs[0][0] === 0 && slabs[slabs.length - 1][1] === D - 1 &&
    slabs.every(([k0, k1], p) => k0 % BRICK === 0 && k1 > k0 && (p === 0 || slabs[p - 1][1] === k0));
  if (!ok) throw new RangeError(`slabs ${JSON.stringify(slabs)} must cover cell layers [0, ${D - 1}] in at most ${count} brick-aligned pieces`);
  return slabs.map(([k0, k1]) => [k0, k1]);
}

export class MeshPool extends EventTarget {
  /**
   * Parameters
   * ----------
   * url : string or URL of worker.js (started as a module worker, once per slab)
   * options.workers : number of workers (default navigator.hardwareConcurrency, 1..MAX_WORKERS)
   */
  constructor(url, { workers } = {}) {
    super();
    const cores = (typeof navigator !== 'undefined' && navigator.hardwareConcurrency) || 2;
    const count = Math.max(1, Math.min(MAX_WORKERS, Math.floor(workers ?? cores)));
    this._workers = [];
    this._onmessage = null;
    this._onerror = null;
    this._pending = []; // requests in order: {kind, id, iso, workers, left, parts, error, t0}
    this._active = 0; // workers serving the current volume
    this._dims = null;
    this._seq = 0;
    /** Cell-layer slabs [[kStart, kEnd], ...] for the next volumes in place of zSlabs' (null: zSlabs). */
    this.slabs = null;
    for (let p = 0; p < count; p++) {
      const worker = new Worker(url, { type: 'module' });
      worker.onmessage = (event) => this._reply(p, event.data);
      worker.onerror = (event) => {
        const error = new Event('error', { cancelable: true });
        error.message = event.message;
        error.filename = event.filename;
        error.workerIndex = p;
        this.dispatchEvent(error);
      };
      this._workers.push(worker);
    }
  }

  /** Number of workers started (not all serve a small volume: see `ready.workers`). */
  get size() {
    return this._workers.length;
  }

  get onmessage() {
    return this._onmessage;
  }

  set onmessage(handler) {
    if (this._onmessage) this.removeEventListener('message', this._onmessage);
    this._onmessage = handler;
    if (handler) this.addEventListener('message', handler);
  }

  get onerror() {
    return this._onerror;
  }

  set onerror(handler) {
    if (this._onerror) this.removeEventListener('error', this._onerror);
    this._onerror = handler;
    if (handler) this.addEventListener('error', handler);
  }

  postMessage(message) {
    const m = message;
    if (m && m.type === 'volume') this._sendVolume(m);
    else if (m && m.type === 'extract') this._sendExtract(m);
    else if (m && m.type === 'recycle') this._recycle(m);
    else this._emit({ type: 'error', id: m && m.id, message: `unknown message type ${m && m.type}`, name: 'Error' });
  }

  terminate() {
    for (const worker of this._workers) worker.terminate();
    this._pending = [];
  }

  _emit(data) {
    this.dispatchEvent(new MessageEvent('message', { data }));
  }

  _sendVolume(m) {
    const { data, dims, spacing, origin, scale, offset } = m;
    if (!(data instanceof Float32Array || data instanceof Uint16Array || data instanceof Uint8Array) || !dims || dims.length !== 3 || data.length !== dims[0] * dims[1] * dims[2]) {
      // Let one worker word the error, as a single worker would.
      this._queue({ kind: 'volume', id: m.id, left: 1, workers: [0] });
      this._workers[0].postMessage({ type: 'volume', data, dims, spacing, origin });
      this._active = 0;
      return;
    }
    const [W, H, D] = dims;
    const WH = W * H;
    const slabs = this.slabs ? checkedSlabs(this.slabs, D, this._workers.length) : zSlabs(D, this._workers.length);
    this._active = slabs.length;
    this._dims = [W, H, D];
    this._queue({ kind: 'volume', id: m.id, left: slabs.length, workers: slabs.map((_, p) => p) });
    slabs.forEach(([k0, k1], p) => {
      // Samples [s0, s1]: BRICK planes below the slab (its kStart stays a brick layer), one above.
      const s0 = Math.max(0, k0 - BRICK);
      const s1 = Math.min(D - 1, k1 + 1);
      const part = data.slice(s0 * WH, (s1 + 1) * WH);
      this._workers[p].postMessage({
        type: 'volume', data: part, dims: [W, H, s1 - s0 + 1], spacing, scale, offset,
        origin: [origin[0], origin[1], origin[2] + s0 * spacing[2]], slab: [k0 - s0, k1 - s0], sampleBase: s0 * WH,
      }, [part.buffer]);
    });
  }

  _sendExtract(m) {
    if (this._active === 0) {
      const reply = { type: 'error', id: m.id, message: "no volume yet: send {type: 'volume', ...} before 'extract'", name: 'Error' };
      if (this._pending.length === 0) queueMicrotask(() => this._emit(reply));
      else this._queue({ kind: 'failed', reply, left: 0, workers: [] });
      return;
    }
    const workers = Array.from({ length: this._active }, (_, p) => p);
    this._queue({ kind: 'extract', id: m.id, iso: m.iso, left: workers.length, workers, parts: [], t0: performance.now() });
    for (const p of workers) this._workers[p].postMessage({ type: 'extract', iso: m.iso, id: m.id, cells: !!m.cells });
  }

  _recycle(m) {
    const parts = m.parts || [];
    parts.forEach((part, p) => {
      if (p >= this._active || !part) return;
      const arrays = Object.fromEntries(MESH_ARRAYS.filter((name) => part[name]?.buffer.byteLength > 0).map((name) => [name, part[name]]));
      this._workers[p].postMessage({ type: 'recycle', ...arrays }, meshBuffers([part]));
    });
  }

  _queue(request) {
    request.seq = this._seq++;
    request.answered = new Set();
    this._pending.push(request);
  }

  /** A worker's reply belongs to the oldest pending request it has not answered yet. */
  _reply(p, data) {
    const request = this._pending.find((r) => r.workers.includes(p) && !r.answered.has(p));
    if (!request) return;
    request.answered.add(p);
    request.left--;
    if (data.type === 'error') request.error = request.error || data;
    else if (request.kind === 'extract') request.parts[p] = data;
    else if (request.kind === 'volume') (request.parts ||= [])[p] = data;
    this._flush();
  }

  /** Answer the finished requests at the head of the queue, in order. */
  _flush() {
    while (this._pending.length > 0 && this._pending[0].left === 0) {
      const request = this._pending.shift();
      if (request.kind === 'failed') this._emit(request.reply);
      else if (request.error) {
        if (request.kind === 'volume') this._active = 0;
        this._emit({ ...request.error, id: request.id });
      } else if (request.kind === 'volume') {
        const parts = request.parts;
        this._emit({
          type: 'ready', indexMs: Math.max(...parts.map((r) => r.indexMs)), dims: [...this._dims],
          range: [Math.min(...parts.map((r) => r.range[0])), Math.max(...parts.map((r) => r.range[1]))],
          workers: parts.length, ...engineOf(parts),
        });
      } else {
        this._emitMesh(request);
      }
    }
  }

  _emitMesh(request) {
    const parts = request.parts.map((m) => ({
      positions: m.positions, normals: m.normals, indices: m.indices, vertexCount: m.vertexCount,
      triangleCount: m.triangleCount,
      ...(m.cells ? { cells: m.cells, cases: m.cases, counts: m.counts, cellCount: m.cellCount } : {}),
    }));
    let merged = null;
    const whole = () => (merged ||= mergeMeshes(parts));
    const reply = {
      type: 'mesh', id: request.id, iso: request.iso, parts,
      get positions() { return whole().positions; },
      get normals() { return whole().normals; },
      get indices() { return whole().indices; },
      vertexCount: parts.reduce((n, m) => n + m.vertexCount, 0),
      triangleCount: parts.reduce((n, m) => n + m.triangleCount, 0),
      ms: performance.now() - request.t0, workerMs: request.parts.map((m) => m.ms),
      engine: engineOf(request.parts).engine,
    };
    this._emit(reply);
  }
}

/** {engine, engineNote} of the slabs' workers' replies: their common engine, else 'mixed'. */
function engineOf(replies) {
  const engines = new Set(replies.map((r) => r.engine));
  const engine = engines.size === 1 ? replies[0].engine : 'mixed';
  const note = replies.find((r) => r.engineNote !== undefined);
  return { engine, engineNote: note ? note.engineNote : undefined };
}

/**
 * One mesh from the slabs' meshes, in order: positions and normals concatenated, each part's indices offset by the vertex count before it.
 *
 * Parameters
 * ----------
 * parts : array of {positions: Float32Array (3n), normals: Float32Array (3n), indices: Uint32Array (3m),
 *   vertexCount: n}
 *
 * Returns
 * -------
 * {positions, normals, indices, vertexCount, triangleCount}
 */
export function mergeMeshes(parts) {
  if (parts.length === 1) {
    const [m] = parts;
    return { positions: m.positions, normals: m.normals, indices: m.indices, vertexCount: m.vertexCount, triangleCount: m.triangleCount };
  }
  let nv = 0;
  let ni = 0;
  for (const m of parts) {
    nv += m.vertexCount;
    ni += m.indices.length;
  }
  const positions = new Float32Array(3 * nv);
  const normals = new Float32Array(3 * nv);
  const indices = new Uint32Array(ni);
  let v = 0;
  let i = 0;
  for (const m of parts) {
    positions.set(m.positions, 3 * v);
    normals.set(m.normals, 3 * v);
    const src = m.indices;
    for (let q = 0; q < src.length; q++) indices[i + q] = src[q] + v;
    v += m.vertexCount;
    i += src.length;
  }
  return { positions, normals, indices, vertexCount: nv, triangleCount: ni / 3 };
}
