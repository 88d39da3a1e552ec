// CPU-side lookups in the loaded volume (world xyz in, values out).

/**
 * An isovalue in the units of the volume's stored samples (value = offset + scale * sample,
 * web/page/loader.js; scale 1 and offset 0 where the volume gives none), as the engines compare it.
 * @param {{scale?: number, offset?: number}} volume
 */
export function toSamples(volume, iso) {
  return (iso - (volume.offset ?? 0)) / (volume.scale ?? 1);
}

/**
 * Outward unit normals (along -grad f, as the bake's level sets) at world points, from central
 * differences of the trilinearly interpolated volume (its stored samples: the map to values has a
 * positive scale, so the direction is the same).
 * @param {{data: Float32Array|Uint16Array|Uint8Array, dims: number[], spacing: number[], origin: number[]}} volume
 * @param {Float32Array} positions  n*3 world xyz
 * @returns {Float32Array} n*3
 */
export function volumeNormals(volume, positions) {
  const [W, H, D] = volume.dims;
  const { data, spacing, origin } = volume;
  const at = (i, j, k) => data[(Math.min(Math.max(k, 0), D - 1) * H + Math.min(Math.max(j, 0), H - 1)) * W + Math.min(Math.max(i, 0), W - 1)];
  const sample = (x, y, z) => {
    const fx = Math.min(Math.max((x - origin[0]) / spacing[0], 0), W - 1);
    const fy = Math.min(Math.max((y - origin[1]) / spacing[1], 0), H - 1);
    const fz = Math.min(Math.max((z - origin[2]) / spacing[2], 0), D - 1);
    const i = Math.min(Math.floor(fx), W - 2 < 0 ? 0 : W - 2);
    const j = Math.min(Math.floor(fy), H - 2 < 0 ? 0 : H - 2);
    const k = Math.min(Math.floor(fz), D - 2 < 0 ? 0 : D - 2);
    const tx = fx - i, ty = fy - j, tz = fz - k;
    const c = (a, b, t) => a + (b - a) * t;
    return c(
      c(c(at(i, j, k), at(i + 1, j, k), tx), c(at(i, j + 1, k), at(i + 1, j + 1, k), tx), ty),
      c(c(at(i, j, k + 1), at(i + 1, j, k + 1), tx), c(at(i, j + 1, k + 1), at(i + 1, j + 1, k + 1), tx), ty),
      tz,
    );
  };
  const n = positions.length / 3;
  const out = new Float32Array(n * 3);
  const [hx, hy, hz] = spacing.map((s) => s * 0.5);
  for (let p = 0; p < n; p++) {
    const x = positions[p * 3], y = positions[p * 3 + 1], z = positions[p * 3 + 2];
    const gx = (sample(x + hx, y, z) - sample(x - hx, y, z)) / (2 * hx);
    const gy = (sample(x, y + hy, z) - sample(x, y - hy, z)) / (2 * hy);
    const gz = (sample(x, y, z + hz) - sample(x, y, z - hz)) / (2 * hz);
    const l = Math.hypot(gx, gy, gz) || 1;
    out[p * 3] = -gx / l;
    out[p * 3 + 1] = -gy / l;
    out[p * 3 + 2] = -gz / l;
  }
  return out;
}
