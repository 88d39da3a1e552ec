// The hybrid view's indirect light on the GPU: the grid's total and indirect radiance as 3D
// textures, and the per-level ambient cubes (worker/levelcubes.py) of the two baked levels that
// bracket the drawn surface's isovalue, in two slots (see INDIRECT_GLSL).

/**
 * The two baked levels with samples that bracket `isovalue` and the blend `t` of the upper, as
 * worker/levelcubes.py `bracket_levels`: outside their range the end one with t = 0.
 * @param {ArrayLike<number>} isovalues  ascending
 * @param {ArrayLike<number>} samples  per level; levels with none bracket nothing
 * @returns {{lo: number, hi: number, t: number} | null}  null when no level has samples
 */
export function bracketLevels(isovalues, samples, isovalue) {
  const present = [];
  for (let l = 0; l < samples.length; l++) if (samples[l] > 0) present.push(l);
  if (!present.length) return null;
  let hi = 0;  // the first present level whose isovalue is >= isovalue (searchsorted, side left)
  while (hi < present.length && isovalues[present[hi]] < isovalue) hi++;
  if (hi === 0) return { lo: present[0], hi: present[0], t: 0 };
  if (hi === present.length) return { lo: present.at(-1), hi: present.at(-1), t: 0 };
  const [lo, up] = [present[hi - 1], present[hi]];
  const span = isovalues[up] - isovalues[lo];
  return { lo, hi: up, t: span > 0 ? (isovalue - isovalues[lo]) / span : 0 };
}

export class IndirectLight {
  /**
   * @param {WebGL2RenderingContext} gl
   * @param {object} data  the loaded job (loader.interpretGridFile): its grid, levels, isovalues
   */
  constructor(gl, data) {
    this.gl = gl;
    this.data = data;
    this.gridTotal = this.#gridTexture(data.grid.total);
    this.gridIndirect = this.#gridTexture(data.grid.indirect);
    this.levelTex = this.#levelTextures(data.levels);   // one per slot, or null
    this.levelSlots = [-1, -1];      // the baked level whose cubes each slot holds
    this.levelWeight = [0, 0];       // and its weight at the current isovalue
    this.levelBracket = null;
    this.levelUploads = 0;           // levels uploaded so far (a new bracket pair uploads what it lacks)
  }

  #gridTexture(rgbaHalf) {
    const gl = this.gl;
    const [W, H, D] = this.data.grid.dims;
    const t = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_3D, t);
    gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
    gl.texImage3D(gl.TEXTURE_3D, 0, gl.RGBA16F, W, H, D, 0, gl.RGBA, gl.HALF_FLOAT, rgbaHalf);
    gl.texParameteri(gl.TEXTURE_3D, gl.TEXTURE_MIN_FILTER, gl.LINEAR);
    gl.texParameteri(gl.TEXTURE_3D, gl.TEXTURE_MAG_FILTER, gl.LINEAR);
    for (const w of [gl.TEXTURE_WRAP_S, gl.TEXTURE_WRAP_T, gl.TEXTURE_WRAP_R]) gl.texParameteri(gl.TEXTURE_3D, w, gl.CLAMP_TO_EDGE);
    return t;
  }

  /** The 3D textures of the two slots of ambient cubes (see INDIRECT_GLSL), or null without cubes. */
  #levelTextures(levels) {
    const gl = this.gl;
    if (!levels) return null;
    const [w, h, d] = levels.dims;
    const depth = 6 * (d + 2);
    const max = gl.getParameter(gl.MAX_3D_TEXTURE_SIZE);
    if (Math.max(w, h, depth) > max) {
      console.warn(`ambient cubes need a ${w}x${h}x${depth} texture, over this GPU's ${max}: hybrid uses the grid's indirect light`);
      return null;
    }
    return [0, 1].map(() => {
      const t = gl.createTexture();
      gl.bindTexture(gl.TEXTURE_3D, t);
      gl.texStorage3D(gl.TEXTURE_3D, 1, gl.RGB16F, w, h, depth);
      gl.texParameteri(gl.TEXTURE_3D, gl.TEXTURE_MIN_FILTER, gl.LINEAR);
      gl.texParameteri(gl.TEXTURE_3D, gl.TEXTURE_MAG_FILTER, gl.LINEAR);
      for (const a of [gl.TEXTURE_WRAP_S, gl.TEXTURE_WRAP_T, gl.TEXTURE_WRAP_R]) gl.texParameteri(gl.TEXTURE_3D, a, gl.CLAMP_TO_EDGE);
      return t;
    });
  }

  /** Upload level `l`'s six bins into slot `slot`, each slab with its edge slices repeated. */
  #uploadLevel(l, slot) {
    const gl = this.gl;
    const { dims: [w, h, d], data } = this.data.levels;
    const slice = w * h * 3;
    gl.bindTexture(gl.TEXTURE_3D, this.levelTex[slot]);
    gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
    for (let b = 0; b < 6; b++) {
      const z0 = b * (d + 2);
      const src = (l * 6 + b) * d * slice;
      gl.texSubImage3D(gl.TEXTURE_3D, 0, 0, 0, z0, w, h, 1, gl.RGB, gl.HALF_FLOAT, data, src);
      gl.texSubImage3D(gl.TEXTURE_3D, 0, 0, 0, z0 + 1, w, h, d, gl.RGB, gl.HALF_FLOAT, data, src);
      gl.texSubImage3D(gl.TEXTURE_3D, 0, 0, 0, z0 + d + 1, w, h, 1, gl.RGB, gl.HALF_FLOAT, data, src + (d - 1) * slice);
    }
    this.levelSlots[slot] = l;
    this.levelUploads++;
  }

  /**
   * The isovalue of the drawn surface, for its indirect light from the ambient cubes: the two
   * baked levels that bracket it (bracketLevels) go into the texture's slots, a level already in
   * one staying where it is, so only a new bracket pair uploads anything. Returns whether the
   * light changed (its weights).
   */
  setLevelIsovalue(iso) {
    const levels = this.data.levels;
    if (!this.levelTex) return false;
    const br = bracketLevels(this.data.isovalues, levels.samples, iso);
    if (!br) return false;
    const need = br.t === 0 || br.lo === br.hi ? [[br.lo, 1]] : [[br.lo, 1 - br.t], [br.hi, br.t]];
    const free = [0, 1].filter((s) => !need.some(([l]) => this.levelSlots[s] === l));
    const weight = [0, 0];
    const t0 = performance.now();
    for (const [l, w] of need) {
      let slot = this.levelSlots.indexOf(l);
      if (slot < 0) {
        this.#uploadLevel(l, slot = free.shift());
        this.levelUploadMs = performance.now() - t0;  // CPU side of the last bracket's uploads
      }
      weight[slot] = w;
    }
    const changed = weight[0] !== this.levelWeight[0] || weight[1] !== this.levelWeight[1];
    this.levelWeight = weight;
    this.levelBracket = { ...br, isovalue: iso };
    return changed;
  }

  /** Where the hybrid indirect light comes from now: the cubes' bracket, or the grid. */
  state() {
    if (!this.levelTex) return { source: 'grid', hasLevels: !!this.data.levels };
    return { source: 'levels', hasLevels: true, ...this.levelBracket, slots: [...this.levelSlots],
             weights: [...this.levelWeight], uploads: this.levelUploads, uploadMs: this.levelUploadMs ?? null };
  }

  /** The uniforms of INDIRECT_GLSL (texture units 2-4). */
  bind(u) {
    const gl = this.gl;
    const g = this.data.grid;
    gl.activeTexture(gl.TEXTURE2);
    gl.bindTexture(gl.TEXTURE_3D, this.gridIndirect);
    gl.uniform1i(u.uGridIndirect, 2);
    gl.uniform3fv(u.uGridOrigin, g.origin);
    gl.uniform3fv(u.uGridSpacing, g.spacing);
    gl.uniform3fv(u.uGridDims, g.dims);
    const has = !!this.levelTex && this.levelBracket !== null;
    gl.uniform1i(u.uHasLevels, has ? 1 : 0);
    [0, 1].forEach((slot) => {
      gl.activeTexture(gl.TEXTURE3 + slot);
      gl.bindTexture(gl.TEXTURE_3D, has ? this.levelTex[slot] : this.gridIndirect);  // a 3D texture either way
      gl.uniform1i(slot ? u.uLevels1 : u.uLevels0, 3 + slot);
    });
    if (has) {
      const lv = this.data.levels;
      gl.uniform3fv(u.uLevelOrigin, lv.origin);
      gl.uniform3fv(u.uLevelSpacing, lv.spacing);
      gl.uniform3fv(u.uLevelDims, lv.dims);
      gl.uniform2fv(u.uLevelWeight, this.levelWeight);
    }
  }
}
