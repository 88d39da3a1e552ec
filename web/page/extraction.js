// The viewer's extraction scheduler: which surface the marching-cubes workers make, and when. One
// request in flight, the latest isovalue wins; while the slider moves, a coarse level
// (mc/detail.js) is shown, and the full level once the slider has rested REST_MS. Meshes go to the
// renderer; the controller (controller.js) draws them.

import { MeshPool, MAX_WORKERS, meshBuffers } from '../mc/pool.js';
import { CoarseLevel, REST_MS } from '../mc/detail.js';
import { hideStatus, recentMean, setNote, setReadout, showStatus } from './ui.js';

export class Extraction {
  /**
   * @param {import('../draw/render.js').Renderer} renderer  takes each mesh and its isovalue
   * @param {number} iso  the isovalue wanted first, volume value units
   * @param {() => void} redraw  asks for a frame (the controller's requestDraw)
   */
  constructor(renderer, iso, redraw) {
    this.renderer = renderer;
    this.redraw = redraw;
    this.worker = null;      // a MeshPool or one mc/worker.js; null where none loads
    this.inFlight = false;
    this.wanted = iso;
    this.nextId = 1;
    this.isoWaiters = [];    // {iso, resolve}: resolved once the full level of iso is shown
    this.timing = { extractMs: null, uploadMs: null, roundTripMs: null, coarseMs: null };
    // On a GPU, where the volume fits a texture, the GPU makes the surface: the workers find only
    // the cut cells and the GPU makes their triangles ('cells': a round trip about 5x shorter than
    // positions and normals from one worker, docs/viewer.md). A renderer that rasterises on the
    // CPU (SwiftShader, llvmpipe) would do that work on the CPU again, far slower (seconds), so
    // there the workers make positions and normals ('cpu'). ?vertices=cells|cpu overrides.
    const askedVertices = new URLSearchParams(location.search).get('vertices');
    this.vertices = !renderer.gpuVertices ? 'cpu'
      : ['cells', 'cpu'].includes(askedVertices) ? askedVertices : renderer.softwareGpu ? 'cpu' : 'cells';
    this.sentAt = 0;
    // meshLevel says which level is shown: 'coarse', 'full' or null before the first mesh.
    this.meshLevel = null;
    this.meshIso = null;     // the isovalue of the surface shown
    this.fullIso = null;     // the isovalue of the last full level
    this.triangles = 0;
    this.sliding = false;
    this.restTimer = 0;
    this.coarse = null;      // the CoarseLevel, or null where the volume needs none
    this.meanExtractMs = recentMean(8);
  }

  /** Whether the full level of the wanted isovalue is shown and the slider rests (input always wins). */
  atRest() {
    return this.meshLevel === 'full' && !this.sliding && this.meshIso === this.wanted;
  }

  /**
   * Start the workers on `volume` (loader.js's, fitted to the GPU).
   * @returns {boolean} whether a worker started
   */
  start(volume) {
    try {
      // Slabs over several workers pay off from 2 cores (measured on 2: a pool of 2 wasm workers
      // sweeps the head at 128^3 and 256^3 1.3-1.5x faster than one); ?workers=N overrides.
      const asked = Number(new URLSearchParams(location.search).get('workers'));
      const cores = navigator.hardwareConcurrency || 1;
      const count = asked > 0 ? asked : (cores >= 2 ? Math.min(Math.max(2, cores - 1), MAX_WORKERS) : 1);
      this.worker = count > 1
        ? new MeshPool(new URL('../mc/worker.js', import.meta.url), { workers: count })
        : new Worker(new URL('../mc/worker.js', import.meta.url), { type: 'module' });
    } catch (e) {
      this.worker = null;
    }
    if (!this.worker) return false;
    this.worker.onerror = (e) => {
      e.preventDefault?.();
      this.worker = null;
      setNote('Surface extraction is unavailable (the marching-cubes worker did not load); showing the box only.');
      hideStatus();
      this.redraw();
    };
    this.worker.onmessage = (e) => this.#received(e.data);
    const v = volume;
    showStatus('Indexing the volume for surface extraction…', { fraction: null });
    this.worker.postMessage({ type: 'volume', data: v.data.slice(), dims: v.dims, spacing: v.spacing, origin: v.origin, scale: v.scale, offset: v.offset });
    this.coarse = CoarseLevel.create(v, (m) => this.#showCoarse(m));
    return true;
  }

  /**
   * Ask for the surface of `c`. `moving`: the slider or the sweep set it (the coarse level then
   * follows until it rests).
   */
  want(c, moving = false) {
    this.wanted = c;
    if (moving && this.coarse) {
      this.sliding = true;
      clearTimeout(this.restTimer);
      this.restTimer = setTimeout(() => { this.sliding = false; this.#extract(); }, REST_MS);
      this.coarse.request(c);
    }
    this.#extract();
  }

  /** Resolves once the full level of `c` is shown (at once where it is). */
  whenShown(c) {
    return new Promise((resolve) => {
      if (this.fullIso === c) resolve(); else this.isoWaiters.push({ iso: c, resolve });
    });
  }

  #extract() {
    if (!this.worker || this.inFlight || this.wanted === this.fullIso || (this.sliding && this.coarse)) return;
    this.inFlight = true;
    this.sentAt = performance.now();
    this.worker.postMessage({ type: 'extract', iso: this.wanted, id: this.nextId++, cells: this.vertices === 'cells' });
  }

  #showCoarse(m) {
    this.timing.coarseMs = m.ms;
    if (this.meshLevel === 'full' && this.meshIso === this.wanted) return;  // the full level is already there
    this.renderer.setLevelIsovalue(m.iso);
    this.renderer.setSurfaceParts([m], m.iso);
    this.meshIso = m.iso;
    this.meshLevel = 'coarse';
    this.triangles = m.triangleCount;
    setReadout('triangles', String(this.triangles));
    this.redraw();
  }

  #received(m) {
    if (m.type === 'ready') {
      hideStatus();
      this.#extract();
    } else if (m.type === 'mesh') {
      this.#showMesh(m);
    } else if (m.type === 'error') {
      this.inFlight = false;
      setNote(`Surface extraction failed: ${m.message ?? 'unknown error'}`);
    }
  }

  #showMesh(m) {
    const { renderer } = this;
    this.inFlight = false;
    const t0 = performance.now();
    const parts = m.parts ?? [m];
    if (this.meshLevel === 'coarse' && m.iso !== this.wanted) {  // the slider moved on: keep the coarse one
      this.worker.postMessage({ type: 'recycle', parts }, meshBuffers(parts));
      this.#extract();
      return;
    }
    renderer.setLevelIsovalue(m.iso);  // the indirect light of the surface drawn, not the slider's
    try {
      renderer.setSurfaceParts(parts, m.iso);
    } catch (error) {
      if (this.vertices === 'cpu' || !(error instanceof RangeError)) throw error;
      // More cut cells than this GPU's textures hold: the workers make the vertices from now on.
      console.warn(`${error.message}: surface vertices are made on the CPU from now on`);
      this.vertices = 'cpu';
      this.#extract();
      return;
    }
    Object.assign(this.timing, { extractMs: m.ms, uploadMs: performance.now() - t0, roundTripMs: t0 - this.sentAt });
    // The GPU holds the mesh now: its buffers go back for the next extraction to write into.
    this.worker.postMessage({ type: 'recycle', parts }, meshBuffers(parts));
    this.meshIso = m.iso;
    this.fullIso = m.iso;
    this.meshLevel = 'full';
    this.triangles = m.triangleCount;
    setReadout('extract-ms', this.meanExtractMs(Number(m.ms)).toFixed(1));
    setReadout('triangles', String(this.triangles));
    this.redraw();
    const waiters = this.isoWaiters;
    for (let i = waiters.length - 1; i >= 0; i--) {
      if (waiters[i].iso === m.iso) { waiters[i].resolve(); waiters.splice(i, 1); }
    }
    this.#extract();
  }
}
