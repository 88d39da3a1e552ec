// Fetching a job: its state, then its volume and grid with byte progress.

import { parseExr, channelAsFloat } from '../formats/exr.js';
import { parseNpy } from '../formats/npy.js';

export class JobError extends Error {
  /** @param {'unknown'|'failed'|'cancelled'|'network'} kind */
  constructor(kind, message) {
    super(message);
    this.name = 'JobError';
    this.kind = kind;
  }
}

/** The job id from `/view/{id}` or `?job=`. */
export function jobIdFromLocation(loc = window.location) {
  const q = new URLSearchParams(loc.search).get('job');
  if (q) return q;
  const m = /\/view\/([^/?#]+)/.exec(loc.pathname);
  return m ? decodeURIComponent(m[1]) : null;
}

/** Request options carrying the page's `?token=` as a bearer token, when it has one. */
export function authorized(init = {}, loc = window.location) {
  const token = new URLSearchParams(loc.search).get('token');
  return token ? { ...init, headers: { ...(init.headers ?? {}), Authorization: `Bearer ${token}` } } : init;
}

/** GET /jobs/{id}; throws JobError('unknown') on 404. */
export async function fetchJob(id) {
  const r = await fetch(`/jobs/${encodeURIComponent(id)}`, authorized({ cache: 'no-store' }));
  if (r.status === 404) throw new JobError('unknown', `No job with id “${id}”.`);
  if (!r.ok) throw new JobError('network', `GET /jobs/${id} answered ${r.status}.`);
  return r.json();
}

/** "about 40 s left", "about 3 min left", "about 2 h left". */
function timeLeft(seconds) {
  if (seconds < 90) return `about ${Math.max(1, Math.ceil(seconds))} s left`;
  if (seconds < 5400) return `about ${Math.round(seconds / 60)} min left`;
  return `about ${Math.round(seconds / 3600)} h left`;
}

/**
 * What to say of a queued or running job. The page reads a `Job` of GET /jobs/{id}
 * (service/models.py) only through variables named `job` and its `JobProgress` through ones named
 * `progress`: the tests check every field read so against the service's OpenAPI schema.
 * @returns {{fraction: number, detail: string}}  e.g. "30 % · 3 / 10 level sets · about 12 s left"
 */
export function describeJob(job) {
  const progress = job.progress;
  const pct = `${Math.round(progress.fraction * 100)} %`;
  const count = progress.levels_total ? `${progress.levels_done} / ${progress.levels_total} level sets` : '';
  // The API's estimate as it gives it: none where it has none, and nothing left once it is 0 (done).
  const eta = progress.eta_seconds > 0 ? timeLeft(progress.eta_seconds) : '';
  return { fraction: progress.fraction, detail: [pct, count, eta].filter(Boolean).join(' · ') };
}

/**
 * Poll the job until it is done, or until `until(job)` holds.
 * @param {(job: object) => void} onState  called with every state seen
 * @param {(job: object) => boolean} [until]  e.g. a partial grid to show: `job.grid_version > 0`
 */
export async function waitForJob(id, onState, intervalMs = 1000, until = () => false) {
  for (;;) {
    const job = await fetchJob(id);
    onState(job);
    if (job.state === 'done' || (job.state === 'running' && until(job))) return job;
    if (job.state === 'failed') throw new JobError('failed', job.error || 'the bake failed');
    if (job.state === 'cancelled') throw new JobError('cancelled', 'the job was cancelled');
    await new Promise((res) => setTimeout(res, intervalMs));
  }
}

/** Bytes per sample of the volume encodings of GET /jobs/{id}/volume (worker/formats/encodings.py). */
const SAMPLE_BYTES = { f32: 4, u16: 2, u8: 1 };

/** Bytes a .npy of the service's `x-volume-shape-zyx` volume holds (header included). */
function npyBytes(headers) {
  const shape = headers.get('x-volume-shape-zyx');
  const bytes = SAMPLE_BYTES[headers.get('x-volume-encoding')] ?? 4;
  return shape ? shape.split(',').reduce((a, b) => a * Number(b), bytes) + 128 : 0;
}

/**
 * Fetch a URL into an ArrayBuffer, reporting (loadedBytes, totalBytes|0).
 * @returns {Promise<{buffer: ArrayBuffer, headers: Headers}>}
 */
export async function fetchWithProgress(url, onProgress) {
  const r = await fetch(url, authorized());
  if (!r.ok) throw new JobError(r.status === 404 ? 'unknown' : 'network', `GET ${url} answered ${r.status}.`);
  // With Content-Encoding the length counts compressed bytes, but the body yields decoded ones.
  const total = r.headers.get('content-encoding') ? npyBytes(r.headers) : Number(r.headers.get('content-length')) || 0;
  if (!r.body) {
    const b = await r.arrayBuffer();
    onProgress(b.byteLength, total);
    return { buffer: b, headers: r.headers };
  }
  const reader = r.body.getReader();
  const chunks = [];
  let loaded = 0;
  for (;;) {
    const { done, value } = await reader.read();
    if (done) break;
    chunks.push(value);
    loaded += value.length;
    onProgress(loaded, total);
  }
  const out = new Uint8Array(loaded);
  let o = 0;
  for (const c of chunks) { out.set(c, o); o += c.length; }
  return { buffer: out.buffer, headers: r.headers };
}

function v3(h, name, fallback) {
  const v = h[name];
  if (!v) {
    if (fallback) return fallback;
    throw new JobError('network', `grid.exr has no ${name} attribute`);
  }
  return Array.from(v);
}

/** The ambient-cube bins of the `levels` part, in file order: normals facing +x, -x, +y, -y, +z, -z. */
export const LEVEL_BINS = ['px', 'nx', 'py', 'ny', 'pz', 'nz'];

/**
 * The `levels` part: every baked level set's ambient cubes of indirect light (worker/levelcubes.py).
 * @param {object} part  parsed part, width w, height L*d*h, 18 HALF channels `<bin>.R/G/B`
 * @param {number} levelCount  L, the file's isovalues
 * @returns {{dims: number[], origin: number[], spacing: number[], samples: Float32Array,
 *   count: number, data: Uint16Array}}  dims (w, h, d), origin and spacing world xyz; `data` the raw
 *   half words in C order (L, 6, d, h, w, 3): level, bin (LEVEL_BINS), z, y, x, RGB, so one
 *   level's bin is a contiguous (d, h, w) RGB block, as texSubImage3D takes it
 * @throws {JobError} when the part disagrees with its header or the file's isovalues
 */
export function interpretLevels(part, levelCount) {
  const h = part.header;
  const dims = v3(h, 'levelDims');
  const [w, hh, d] = dims;
  const samples = Float32Array.from(h.levelSamples ?? []);
  if (samples.length !== levelCount) {
    throw new JobError('network', `levels part has ${samples.length} sample counts for ${levelCount} isovalues`);
  }
  if (part.width !== w || part.height !== levelCount * d * hh) {
    throw new JobError('network', `levels part is ${part.width}x${part.height}, levelDims say ${w}x${levelCount * d * hh}`);
  }
  const n = w * hh * d;
  const data = new Uint16Array(levelCount * 6 * n * 3);
  LEVEL_BINS.forEach((bin, b) => ['R', 'G', 'B'].forEach((c, k) => {
    const ch = part.channels[`${bin}.${c}`];
    if (!ch || ch.type !== 'half') throw new JobError('network', `levels part has no HALF channel ${bin}.${c}`);
    for (let l = 0; l < levelCount; l++) {
      const src = ch.data.subarray(l * n, (l + 1) * n);
      const o = (l * 6 + b) * n * 3 + k;
      for (let p = 0; p < n; p++) data[o + 3 * p] = src[p];
    }
  }));
  return { dims, origin: v3(h, 'levelOrigin'), spacing: v3(h, 'levelSpacing'), samples, count: levelCount, data };
}

/**
 * Turn the parsed grid.exr into the viewer's data.
 * @returns {{grid, walls, levels, volumeMeta, isovalues: Float32Array, scene: object, bake: object}}
 *   `levels` is null for a file without the `levels` part (see interpretLevels)
 */
export function interpretGridFile(parts) {
  const grid = parts.find((p) => p.name === 'grid') ?? parts[0];
  const walls = parts.find((p) => p.name === 'walls');
  const levels = parts.find((p) => p.name === 'levels');
  const h = grid.header;
  const dims = v3(h, 'gridDims');
  const [W, H, D] = dims;
  if (grid.width !== W || grid.height !== H * D) {
    throw new JobError('network', `grid part is ${grid.width}x${grid.height}, gridDims say ${W}x${H * D}`);
  }
  const interleave = (prefix) => {
    const n = W * H * D;
    const out = new Uint16Array(n * 4);
    const names = ['R', 'G', 'B', 'A'].map((c) => `${prefix}.${c}`);
    names.forEach((name, c) => {
      const ch = grid.channels[name];
      if (!ch) {
        if (c === 3) { for (let i = 0; i < n; i++) out[i * 4 + 3] = 0x3c00; return; } // alpha 1
        throw new JobError('network', `grid part has no channel ${name}`);
      }
      const src = ch.type === 'half' ? ch.data : null;
      if (!src) throw new JobError('network', `grid channel ${name} is ${ch.type}, expected half`);
      for (let i = 0; i < n; i++) out[i * 4 + c] = src[i];
    });
    return out;
  };
  // A header that does not parse is an error the page shows, not an empty object.
  const parseJson = (name) => {
    if (!h[name]) return null;
    try { return JSON.parse(h[name]); } catch (e) { throw new JobError('network', `grid.exr's ${name} attribute is not JSON: ${e.message}`); }
  };
  const result = {
    grid: {
      dims, origin: v3(h, 'gridOrigin'), spacing: v3(h, 'gridSpacing'),
      total: interleave('total'), indirect: interleave('indirect'),
    },
    volumeMeta: {
      dims: v3(h, 'volumeDims', dims), origin: v3(h, 'volumeOrigin', [0, 0, 0]),
      spacing: v3(h, 'volumeSpacing', [1, 1, 1]),
    },
    isovalues: Float32Array.from(h.isovalues ?? []),
    // The bake's own estimate of the hybrid view's error per baked level (worker/crossval.py; -1
    // where a level has no samples) and overall, or null for a file without it; the version of a
    // partial grid of a running job (null for a finished one).
    errorEstimate: h.errorEstimate ? { perLevel: Float32Array.from(h.errorEstimate), overall: h.errorEstimateOverall ?? -1 } : null,
    previewVersion: h.previewVersion ?? null,
    scene: parseJson('scene'),
    bake: parseJson('bake') ?? {},
    walls: null,
    levels: null,
  };
  if (levels) result.levels = interpretLevels(levels, result.isovalues.length);
  if (walls) {
    const wh = walls.header;
    const rgb = (prefix) => {
      const n = walls.width * walls.height;
      const out = new Float32Array(n * 3);
      ['R', 'G', 'B'].forEach((c, k) => {
        const src = channelAsFloat(walls, `${prefix}.${c}`);
        for (let i = 0; i < n; i++) out[i * 3 + k] = src[i];
      });
      return out;
    };
    result.walls = {
      vertexCount: walls.width, levels: walls.height,
      positions: Float32Array.from(wh.wallVertices ?? []),
      normals: Float32Array.from(wh.wallNormals ?? []),
      albedo: Float32Array.from(wh.wallAlbedo ?? []),
      indices: Uint32Array.from(wh.wallFaces ?? []),
      total: rgb('total'), indirect: rgb('indirect'),
    };
  }
  return result;
}

/** The sample arrays the page keeps a volume in, by .npy dtype, and their encoding's name. */
const SMALL_TYPES = { '|u1': 'u8', '<u2': 'u16', '<f4': 'f32' };

/**
 * The volume's samples and their map to values, from its .npy and the headers it came with:
 * uint8, uint16 and float32 samples stay in their own type (value = offset + scale * sample, by
 * the x-volume-scale and x-volume-offset headers of GET /jobs/{id}/volume, else 1 and 0); other
 * dtypes become float32 values.
 * @param {ArrayBuffer} buffer  the .npy
 * @param {Headers} [headers]
 * @returns {{data: Float32Array|Uint16Array|Uint8Array, shape: number[], scale: number,
 *   offset: number, encoding: string, exact: boolean}}
 * @throws {JobError} for a scale that is not positive or an offset that is not finite
 */
export function volumeSamples(buffer, headers = new Headers()) {
  const npy = parseNpy(buffer);
  const encoding = SMALL_TYPES[npy.dtype];
  const scale = encoding ? Number(headers.get('x-volume-scale') ?? 1) : 1;
  const offset = encoding ? Number(headers.get('x-volume-offset') ?? 0) : 0;
  if (!(scale > 0 && scale < Infinity && Number.isFinite(offset))) {
    throw new JobError('network', `volume has scale ${scale} and offset ${offset}; expected a positive scale`);
  }
  return {
    data: encoding ? npy.data : Float32Array.from(npy.data), shape: npy.shape, scale, offset,
    encoding: encoding ?? 'f32', exact: headers.get('x-volume-exact') !== '0',
  };
}

/**
 * The viewer's data from a grid.exr and a volume .npy.
 * @param {ArrayBuffer} gridBuffer
 * @param {ArrayBuffer} volumeBuffer
 * @param {Headers} [volumeHeaders]  the volume's response headers (volumeSamples)
 * @returns {Promise<object>}  interpretGridFile's data, with `volume`: {data (the samples, a
 *   Float32Array, Uint16Array or Uint8Array, C-order (z, y, x)), dims [W, H, D], spacing, origin
 *   (world xyz), scale, offset (value = offset + scale * sample), encoding, exact (false where
 *   quantised)}
 */
export async function decodeJobData(gridBuffer, volumeBuffer, volumeHeaders = new Headers()) {
  const data = interpretGridFile(await parseExr(gridBuffer));
  const samples = volumeSamples(volumeBuffer, volumeHeaders);
  if (samples.shape.length !== 3) throw new JobError('network', `volume has shape (${samples.shape}), expected 3 dims`);
  const [D, H, W] = samples.shape;
  data.volume = {
    data: samples.data, dims: [W, H, D], spacing: data.volumeMeta.spacing, origin: data.volumeMeta.origin,
    scale: samples.scale, offset: samples.offset, encoding: samples.encoding, exact: samples.exact,
  };
  return data;
}

/** `bytes` itself, or the bytes it holds when it is gzip (a published volume, fetched as stored). */
async function gunzipped(bytes) {
  const head = new Uint8Array(bytes, 0, Math.min(2, bytes.byteLength));
  if (head[0] !== 0x1f || head[1] !== 0x8b) return bytes;
  return new Response(new Blob([bytes]).stream().pipeThrough(new DecompressionStream('gzip'))).arrayBuffer();
}

/**
 * Download and decode a grid and a volume (decodeJobData): the page's one loader, whether the
 * files come from the API or from a published folder.
 * @param {{grid: string, volume: string, volumeHeaders?: object}} urls  `volumeHeaders` stand
 *   for the volume response's own x-volume-* headers where its host sends none (a manifest's)
 * @param {(fraction: number, text: string) => void} onProgress
 */
export async function loadViewerData({ grid: gridUrl, volume: volumeUrl, volumeHeaders = null }, onProgress) {
  const loaded = { grid: 0, volume: 0 };
  const totals = { grid: 0, volume: 0 };
  const report = () => {
    const t = totals.grid + totals.volume;
    const l = Math.min(loaded.grid + loaded.volume, t || Infinity);
    const mb = (x) => (x / 1048576).toFixed(1);
    onProgress(t ? l / t : 0, t ? `${mb(l)} / ${mb(t)} MB` : `${mb(l)} MB`);
  };
  const get = (key, url) => fetchWithProgress(url, (l, t) => { loaded[key] = l; totals[key] = t; report(); });
  const [grid, volume] = await Promise.all([get('grid', gridUrl), get('volume', volumeUrl)]);
  onProgress(1, 'decoding');
  return decodeJobData(grid.buffer, await gunzipped(volume.buffer), volumeHeaders ? new Headers(volumeHeaders) : volume.headers);
}

/**
 * Download and decode a finished job's grid and volume (loadViewerData).
 * @param {(fraction: number, text: string) => void} onProgress
 * @param {string} [encoding]  of the volume download (worker/formats/encodings.py): 'auto' (default; 8 or
 *   16 bits), 'u16', 'u8' or 'f32'
 */
export async function loadJobData(id, onProgress, encoding = 'auto') {
  const base = `/jobs/${encodeURIComponent(id)}`;
  return loadViewerData({ grid: `${base}/grid.exr`, volume: `${base}/volume?encoding=${encodeURIComponent(encoding)}` }, onProgress);
}

/** The manifest of a published folder this page belongs to (its `illumgrid-manifest` meta), or null. */
export function manifestUrl(doc = document) {
  const href = doc.querySelector('meta[name="illumgrid-manifest"]')?.content;
  return href ? new URL(href, doc.baseURI).href : null;
}

/**
 * A published folder's manifest (cli/publish.py `Manifest`) and its grid and volume
 * (loadViewerData), the files named relative to the manifest.
 * @returns {Promise<{manifest: object, data: object}>}
 */
export async function loadPublished(url, onProgress) {
  const r = await fetch(url, { cache: 'no-store' });
  if (!r.ok) throw new JobError(r.status === 404 ? 'unknown' : 'network', `GET ${url} answered ${r.status}.`);
  const manifest = await r.json();
  const at = (name) => new URL(name, r.url).href;
  const data = await loadViewerData({ grid: at(manifest.grid.file), volume: at(manifest.volume.file), volumeHeaders: manifest.volume.headers }, onProgress);
  return { manifest, data };
}

/**
 * Download and decode a job's grid.exr alone (interpretGridFile): the newer partial grid of a
 * running job, or its finished grid.
 * @returns {Promise<object>}  interpretGridFile's data
 */
export async function loadGridFile(id) {
  const { buffer } = await fetchWithProgress(`/jobs/${encodeURIComponent(id)}/grid.exr`, () => {});
  return interpretGridFile(await parseExr(buffer));
}
