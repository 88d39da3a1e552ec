// Levels of detail in the page: the finest level of the volume that fits the GPU, and the coarse
// level extracted while the slider moves (both made in a worker by coarse.js's downsample).

import { coarseFactor, fitFactor, levelDims } from './coarse.js';

/** The 3D texture bytes the page allows the volume, whatever the GPU reports (512 MiB). */
export const TEXTURE_BUDGET = 512 * 1048576;

/** How long the slider rests before the full level is extracted, ms. */
export const REST_MS = 150;

const WORKER_URL = new URL('./worker.js', import.meta.url);  // beside this module, wherever the page is served

/**
 * The GPU's limits for the volume texture: MAX_3D_TEXTURE_SIZE (lowered by the page's `?max3d=N`,
 * a test-only override that stands for a smaller GPU) and TEXTURE_BUDGET.
 * @param {WebGL2RenderingContext} gl
 * @returns {{maxSize: number, budgetBytes: number}}
 */
export function textureLimits(gl, search = window.location.search) {
  const asked = Number(new URLSearchParams(search).get('max3d'));
  const max = gl.getParameter(gl.MAX_3D_TEXTURE_SIZE);
  return { maxSize: asked > 0 ? Math.min(asked, max) : max, budgetBytes: TEXTURE_BUDGET };
}

/** Ask a fresh worker.js for the level of factor `factor` of `volume` (a copy is sent). */
function downsampleInWorker(volume, factor) {
  return new Promise((resolve, reject) => {
    const worker = new Worker(WORKER_URL, { type: 'module' });
    const data = volume.data.slice();
    worker.onmessage = (e) => {
      worker.terminate();
      if (e.data.type === 'downsampled') resolve(e.data);
      else reject(new Error(e.data.message ?? 'downsampling failed'));
    };
    worker.onerror = (e) => { worker.terminate(); reject(new Error(e.message ?? 'the downsampling worker did not load')); };
    const { dims, spacing, origin, scale, offset } = volume;
    worker.postMessage({ type: 'downsample', data, dims, spacing, origin, scale, offset, factor }, [data.buffer]);
  });
}

/**
 * The finest level of `volume` within `limits` (textureLimits): the volume itself where it fits,
 * else its level of the smallest factor that does, downsampled in a worker, with a note to show.
 * @param {{data, dims, spacing, origin, scale, offset}} volume  loader.js's
 * @returns {Promise<{volume: object, factor: number, note: string}>}  volume with the same fields
 *   (and the loader's encoding and exactness); note '' where the volume fits
 */
export async function fitToGpu(volume, limits) {
  const factor = fitFactor(volume.dims, volume.data.BYTES_PER_ELEMENT, limits.maxSize, limits.budgetBytes);
  if (factor === 1) return { volume, factor, note: '' };
  const level = await downsampleInWorker(volume, factor);
  const fine = volume.dims.join(' x ');
  const note = `The volume (${fine}) is over this GPU's limits (3D textures of ${limits.maxSize} per side, ` +
    `${Math.round(limits.budgetBytes / 1048576)} MB): shown at 1/${factor} resolution, ${levelDims(volume.dims, factor).join(' x ')}.`;
  return {
    volume: { ...volume, data: level.data, dims: level.dims, spacing: level.spacing, origin: level.origin },
    factor, note,
  };
}

/**
 * The coarse level shown while the slider moves: one worker.js holding the volume's level of
 * coarse.js's coarseFactor (`?coarse=F` sets F, 0 or 1 turns it off), extracting CPU meshes, one
 * request in flight, the latest isovalue next.
 */
export class CoarseLevel {
  /**
   * @param {{data, dims, spacing, origin, scale, offset}} volume
   * @param {(mesh: object) => void} onMesh  called with each mesh (worker.js's 'mesh' reply)
   * @returns {CoarseLevel | null}  null where the volume is small enough to need no coarse level
   */
  static create(volume, onMesh, search = window.location.search) {
    const asked = new URLSearchParams(search).get('coarse');
    const factor = asked !== null ? Math.floor(Number(asked)) : coarseFactor(volume.dims);
    if (!(factor > 1)) return null;
    return new CoarseLevel(volume, factor, onMesh);
  }

  constructor(volume, factor, onMesh) {
    this.factor = factor;
    this.ready = false;
    this.busy = false;
    this.wanted = null;
    this.lastIso = null; // the isovalue of the last extraction (none since the last request)
    this.nextId = 1;
    this.worker = new Worker(WORKER_URL, { type: 'module' });
    this.worker.onmessage = (e) => {
      const m = e.data;
      if (m.type === 'ready') {
        this.ready = true;
        this.dims = m.dims;
        this.#next();
      } else if (m.type === 'mesh') {
        this.busy = false;
        onMesh(m);
        this.worker.postMessage({ type: 'recycle', positions: m.positions, normals: m.normals, indices: m.indices },
          [m.positions.buffer, m.normals.buffer, m.indices.buffer]);
        this.#next();
      } else if (m.type === 'error') {
        this.busy = false;
        console.warn(`coarse level: ${m.message}`);
      }
    };
    const data = volume.data.slice();
    const { dims, spacing, origin, scale, offset } = volume;
    this.worker.postMessage({ type: 'volume', data, dims, spacing, origin, scale, offset, downsample: factor }, [data.buffer]);
  }

  /** Extract `iso` once the worker is free (a later request replaces an earlier waiting one). */
  request(iso) {
    this.wanted = iso;
    this.lastIso = null;
    this.#next();
  }

  #next() {
    if (!this.ready || this.busy || this.wanted === null || this.wanted === this.lastIso) return;
    this.busy = true;
    this.lastIso = this.wanted;
    this.worker.postMessage({ type: 'extract', iso: this.wanted, id: this.nextId++ });
  }
}
