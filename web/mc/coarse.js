/**
 * Coarser copies of the volume: the downsampling (run in a Web Worker, worker.js), the factor
 * that fits a GPU's 3D-texture limits, and the factor of the level extracted while the slider
 * moves. No DOM, no GL.
 *
 * A level of factor f keeps every f-th sample position along each axis: coarse sample (i, j, k)
 * sits at fine sample (f i, f j, f k), so the origin stays and the spacing is f times the fine
 * one, with floor((n - 1) / f) + 1 samples along an axis of n (up to f - 1 fine samples at the far
 * end are left out). Its value is the fine samples under a separable tent of half-width f around
 * that position (weights f - |d| for offsets |d| < f, renormalised where the tent passes the
 * border): a low-pass, so noise does not alias into the coarse surface. 8- and 16-bit samples stay
 * in their type (rounded) with the same scale and offset.
 */

/** The coarse level while sliding holds about this many samples at most (2^22, 128 x 128 x 256). */
export const COARSE_SAMPLES = 1 << 22;

/**
 * The factor (2, 4, 8, ...) of the level extracted while the slider moves: the smallest that
 * brings the volume to COARSE_SAMPLES; 1 (none) for a volume already that small.
 * @param {number[]} dims  [W, H, D]
 */
export function coarseFactor(dims) {
  let f = 1;
  while (levelDims(dims, f).reduce((a, b) => a * b, 1) > COARSE_SAMPLES) f *= 2;
  return f;
}

/**
 * The smallest factor (1, 2, 4, ...) at which a volume fits a GPU: its largest dim at most
 * `maxSize` (MAX_3D_TEXTURE_SIZE) and its samples at most `budgetBytes`.
 * @param {number[]} dims  [W, H, D]
 * @param {number} bytesPerSample  4, 2 or 1
 */
export function fitFactor(dims, bytesPerSample, maxSize, budgetBytes) {
  let f = 1;
  for (;;) {
    const d = levelDims(dims, f);
    if (Math.max(...d) <= maxSize && d[0] * d[1] * d[2] * bytesPerSample <= budgetBytes) return f;
    if (d.every((n) => n <= 2)) return f;
    f *= 2;
  }
}

/** Sample counts [W', H', D'] of the level of factor f (at least 2 along each axis). */
export function levelDims(dims, f) {
  return dims.map((n) => Math.max(2, Math.floor((n - 1) / f) + 1));
}

/**
 * Tent weights along one axis: for every coarse index c, the first fine index it reads, and its
 * weights over fine indices first, first + 1, ..., normalised to sum 1.
 */
function tent(n, f, m) {
  return Array.from({ length: m }, (_, c) => {
    const first = Math.max(0, f * c - f + 1);
    const last = Math.min(n - 1, f * c + f - 1);
    const w = [];
    for (let q = first; q <= last; q++) w.push(f - Math.abs(q - f * c));
    const sum = w.reduce((a, b) => a + b, 0);
    return { first, weights: Float64Array.from(w, (x) => x / sum) };
  });
}

/**
 * The level of factor `factor` of a volume (see the module's notes), one fine z plane at a time:
 * besides the result it holds two coarse planes and one fine plane filtered along x, as float64.
 *
 * Parameters
 * ----------
 * volume : {data: Float32Array|Uint16Array|Uint8Array (C-order (z, y, x)), dims: [W, H, D],
 *   spacing, origin (world xyz), scale?, offset?}
 * factor : 1, 2, 4, ...
 *
 * Returns
 * -------
 * {data (the same array type), dims, spacing, origin, scale, offset, factor}
 */
export function downsample(volume, factor) {
  const { data, dims, spacing, origin } = volume;
  const [W, H, D] = dims;
  const [w, h, d] = levelDims(dims, factor);
  const out = new data.constructor(w * h * d);
  const integer = !(data instanceof Float32Array);
  const tx = tent(W, factor, w);
  const ty = tent(H, factor, h);
  const tz = tent(D, factor, d);
  const rows = new Float64Array(w * H); // one fine plane, filtered along x
  const acc = [new Float64Array(w * h), new Float64Array(w * h)]; // coarse planes c and c + 1
  const accPlane = [0, 1];
  const emit = (slot) => {
    const c = accPlane[slot];
    const a = acc[slot];
    const o = c * w * h;
    for (let p = 0; p < w * h; p++) out[o + p] = integer ? Math.round(a[p]) : a[p];
    a.fill(0);
    accPlane[slot] = c + 2;
  };
  for (let k = 0; k < D; k++) {
    const plane = k * W * H;
    for (let j = 0; j < H; j++) {
      const row = plane + j * W;
      for (let i = 0; i < w; i++) {
        const { first, weights } = tx[i];
        let s = 0;
        for (let q = 0; q < weights.length; q++) s += weights[q] * data[row + first + q];
        rows[j * w + i] = s;
      }
    }
    // Coarse planes that read fine plane k: c with |k - f c| < f.
    for (let c = Math.max(0, Math.ceil((k - factor + 1) / factor)); c <= Math.min(d - 1, Math.floor((k + factor - 1) / factor)); c++) {
      const wz = tz[c].weights[k - tz[c].first];
      const a = acc[c & 1];
      for (let j = 0; j < h; j++) {
        const { first, weights } = ty[j];
        for (let q = 0; q < weights.length; q++) {
          const wy = wz * weights[q];
          const r = (first + q) * w;
          for (let i = 0; i < w; i++) a[j * w + i] += wy * rows[r + i];
        }
      }
    }
    // A coarse plane is complete once its tent's last fine plane is in.
    for (let slot = 0; slot < 2; slot++) {
      const c = accPlane[slot];
      if (c < d && k === Math.min(D - 1, factor * c + factor - 1)) emit(slot);
    }
  }
  return {
    data: out, dims: [w, h, d], spacing: spacing.map((s) => s * factor), origin: [...origin],
    scale: volume.scale ?? 1, offset: volume.offset ?? 0, factor,
  };
}
