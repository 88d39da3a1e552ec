// WebGL2 drawing: the isosurface, the Cornell box walls, the light, and live area-light shadows.
//
// Direct light is computed per fragment from a set of N stratified points on the light rectangle,
// each with six depth faces (shadows.js), drawn a few points per frame after each new mesh. While
// the view rests, the frames of fresh sets (new jitter in every stratum, sub-pixel camera jitter)
// are averaged in linear radiance (accumulation.js), so penumbrae and edges converge without
// banding; a new surface, camera, size or setting restarts the average. Indirect light comes from
// the grid file (indirect.js); a surface made on the GPU from cut cells from cells.js; shader
// source lives in the *.glsl.js modules beside their users. All positions are world xyz.

import { lookAt, multiply, perspective, sub, length, add } from '../gl/math.js';
import { Accumulation, BACKGROUND, halton } from '../light/accumulation.js';
import { CellTriangles, volumeTexture } from '../mc/cells.js';
import { GpuMesh, probePoints } from '../gl/gpu-mesh.js';
import { IndirectLight } from '../light/indirect.js';
import { DEFAULT_BOUNCES, MIN_SHOWN_PASSES, RestEstimate, restPathsFor } from '../light/rest.js';
import { SOFTWARE_RENDERERS, compile, rendererName } from '../gl/programs.js';
import { ShadowMaps } from '../light/shadows.js';
import { MAX_LIGHT_POINTS } from '../light/shade.glsl.js';
import { INDIRECT_PROBE_FS, PROBE_FS, PROBE_VS, SCENE_FS, SCENE_VS } from '../light/passes.glsl.js';

// What the page, the tests and the benchmarks take from the renderer, wherever it is defined.
export { ACNE, MAX_LIGHT_POINTS } from '../light/shade.glsl.js';
export { OrbitCamera } from './camera.js';
export { CellTriangles, volumeTexture } from '../mc/cells.js';
export { GpuMesh } from '../gl/gpu-mesh.js';
export { rendererName } from '../gl/programs.js';

export class WebGLUnavailableError extends Error {
  constructor(message) {
    super(message);
    this.name = 'WebGLUnavailableError';
  }
}

/**
 * Owns the GL context and everything drawn in it.
 *
 * @param {HTMLCanvasElement} canvas
 * @param {object} data    the loaded job (see loader.interpretGridFile)
 * @param {object} scene   readScene() output
 * @param {(k: number) => number[][]} lightSet  the k-th set of world xyz points on the light (at
 *   most MAX_LIGHT_POINTS, stratified; a fresh jitter for every k)
 * @param {{shadowSize?: number, maxFrames?: number, bounces?: number, restPaths?: number|null,
 *   restShownFrom?: number}} [options]
 *   shadow face size in texels; how many light sets a resting view averages before it stops
 *   refining; the at-rest paths' bounces, how many paths per vertex they stop after (null: as
 *   rest.js restPathsFor decides for this renderer) and the passes before they are shown
 * @throws {WebGLUnavailableError} when WebGL2 is missing
 */
export class Renderer {
  constructor(canvas, data, scene, lightSet, { shadowSize = 256, maxFrames = 32, bounces = DEFAULT_BOUNCES, restPaths = null,
    restShownFrom = MIN_SHOWN_PASSES } = {}) {
    const gl = canvas.getContext('webgl2', { antialias: true, preserveDrawingBuffer: false });
    if (!gl) throw new WebGLUnavailableError('This browser has no WebGL2, which the viewer needs.');
    this.canvas = canvas;
    this.gl = gl;
    this.scene = scene;
    this.data = data;
    this.lightSet = (k) => lightSet(k).slice(0, MAX_LIGHT_POINTS);
    this.setIndex = 0;
    this.lightPoints = this.lightSet(0);
    this.pointsReady = 0;
    this.maxFrames = maxFrames;
    this.frames = 0;          // light sets averaged into the accumulation target
    this.accumKey = null;     // what the average was taken of (camera, size, settings)
    this.version = 0;         // bumped when the walls' colours or the indirect light change
    this.floatTargets = !!gl.getExtension('EXT_color_buffer_float');

    this.sceneProg = compile(gl, SCENE_VS, SCENE_FS);
    /** The volume as an R32F 3D texture, for surfaces as cut cells; null where it does not fit. */
    this.volumeTex = volumeTexture(gl, data.volume);
    /** Whether this renderer takes surfaces as cut cells (the GPU makes their triangles from the
     * volume texture). */
    this.gpuVertices = !!this.volumeTex;
    /** The renderer's name, and whether it rasterises on the CPU (SwiftShader, llvmpipe, ...). */
    this.gpuName = rendererName(gl);
    this.softwareGpu = SOFTWARE_RENDERERS.test(this.gpuName);
    if (this.volumeTex) {
      this.cellTriangles = new CellTriangles(gl, data.volume, this.volumeTex);
    }
    this.probeProg = compile(gl, PROBE_VS, PROBE_FS);
    this.indirectProbeProg = compile(gl, PROBE_VS, INDIRECT_PROBE_FS);
    this.accumulation = this.floatTargets ? new Accumulation(gl) : null;
    this.indirect = new IndirectLight(gl, data);

    this.surface = new GpuMesh(gl);
    this.walls = new GpuMesh(gl);
    this.light = new GpuMesh(gl);
    this.#buildWalls();
    this.#buildLight();

    const { lo, hi } = this.bounds();
    this.shadows = new ShadowMaps(gl, shadowSize, 2 * length(sub(hi, lo)));
    this.settings = { mode: 'hybrid', specular: true, walls: true, exposure: 1 };
    /** The view at rest traces its own indirect light (hybrid mode, float targets only): on a
     * GPU by default, on a renderer that rasterises on the CPU where ?paths=N asks. */
    this.restPaths = restPathsFor(restPaths, this.softwareGpu);
    this.rest = this.floatTargets && this.restPaths > 0
      ? new RestEstimate(gl, scene, data.scene, { bounces, diagonal: length(sub(hi, lo)), shownFrom: restShownFrom }) : null;
  }

  /** The isovalue of the drawn surface, for its indirect light (IndirectLight.setLevelIsovalue). */
  setLevelIsovalue(iso) {
    if (this.indirect.setLevelIsovalue(iso)) { this.version++; this.#restReset(); }
  }

  /** Where the hybrid indirect light comes from now: the ambient cubes' bracket, or the grid. */
  levelState() { return this.indirect.state(); }

  /**
   * Take the baked lighting of a newer grid file of the same job (a running job's next partial
   * grid, or its finished one): grid, walls, per-level cubes and isovalues; the volume and the
   * surface stay. Call setLevelIsovalue and setWallIsovalue after it.
   */
  setLighting(data) {
    const old = this.indirect;
    this.data = { ...this.data, grid: data.grid, walls: data.walls, levels: data.levels, isovalues: data.isovalues };
    this.indirect = new IndirectLight(this.gl, this.data);
    for (const v of Object.values(old).flat()) if (v instanceof WebGLTexture) this.gl.deleteTexture(v);
    this.#buildWalls();
    this.version++;
    this.#restReset();
  }

  /** The running mean's float targets (web/draw/frame.js reads them), or null. */
  get targets() { return this.accumulation?.targets ?? null; }

  #buildWalls() {
    const w = this.data.walls;
    if (!w || !w.vertexCount) return;
    this.walls.attribute(0, w.positions);
    this.walls.attribute(1, w.normals);
    this.walls.attribute(3, w.albedo.length ? w.albedo : new Float32Array(w.vertexCount * 3).fill(0.7));
    this.walls.attribute(2, new Float32Array(w.vertexCount * 3), this.gl.DYNAMIC_DRAW);
    this.walls.indices(w.indices);
  }

  #buildLight() {
    const L = this.scene.light;
    // In the ceiling's plane, where the tracer has it: drawn with a depth offset toward the eye
    // (draw) so it does not fight with the wall, not moved off the plane (the former 1e-3 of its
    // edge moved its outline by 0.06 pixel at the folded demo's 320x240 view).
    const c = L.corner;
    const p = [c, add(c, L.edgeU), add(add(c, L.edgeU), L.edgeV), add(c, L.edgeV)].flat();
    this.light.attribute(0, new Float32Array(p));
    this.light.attribute(1, new Float32Array([0, 1, 2, 3].flatMap(() => L.normal)));
    this.light.indices(new Uint32Array([0, 1, 2, 0, 2, 3]));
  }

  /** World xyz box of everything drawn: the walls if any, else the volume. */
  bounds() {
    const w = this.data.walls;
    const lo = [Infinity, Infinity, Infinity];
    const hi = [-Infinity, -Infinity, -Infinity];
    if (w && w.vertexCount) {
      for (let i = 0; i < w.positions.length; i += 3) {
        for (let a = 0; a < 3; a++) {
          lo[a] = Math.min(lo[a], w.positions[i + a]);
          hi[a] = Math.max(hi[a], w.positions[i + a]);
        }
      }
      return { lo, hi };
    }
    const v = this.data.volume;
    return { lo: [...v.origin], hi: v.origin.map((o, a) => o + (v.dims[a] - 1) * v.spacing[a]) };
  }

  /** Replace the isosurface mesh (world xyz positions and normals, Uint32 triangle indices). */
  setSurface(positions, normals, indices) {
    this.setSurfaceParts([{ positions, normals, indices }]);
  }

  /**
   * Replace the isosurface mesh by parts, each indexing its own vertices: {positions, normals,
   * indices}, or where `gpuVertices` is true, as cut cells {cells, cases, counts} (mc.js's
   * extractCells, counting the samples of data.volume). `iso` is the isovalue they were
   * extracted at (the cells' triangles are made at it).
   */
  setSurfaceParts(parts, iso) {
    if (parts.some((m) => m.cells) && !this.volumeTex) throw new Error('cut cells need the volume texture (gpuVertices is false)');
    const cells = parts.length > 0 && parts.every((m) => m.cells);
    if (cells) this.cellTriangles.fill(this.surface, parts, iso);
    else this.surface.setParts(parts);
    this.surface.perVertex(4, null);
    this.rest?.setSurface(parts, cells ? () => this.surface.readTriangleList() : null);
    // New shadows from the first light set again, and a new average.
    this.#useLightSet(0);
    this.frames = 0;
  }

  #useLightSet(k) {
    this.setIndex = k;
    this.lightPoints = this.lightSet(k);
    this.pointsReady = 0;
  }

  /** Wall radiance for isovalue `iso`: a monotone cubic in value through the baked levels around
   * it (wallColoursAt, as worker/ruler/shade.py `wall_colours_at`). */
  setWallIsovalue(iso, isovalues) {
    const w = this.data.walls;
    if (!w || !w.vertexCount) return;
    const src = this.settings.mode === 'grid' ? w.total : w.indirect;
    const colours = wallColoursAt(src, w.vertexCount * 3, isovalues, iso);
    this.walls.attribute(2, colours, this.gl.DYNAMIC_DRAW);
    this.wallIso = iso;
    this.version++;
    // The at-rest paths read the walls' baked indirect light, as the hybrid view draws it.
    const indirect = this.settings.mode === 'hybrid' ? colours : wallColoursAt(w.indirect, w.vertexCount * 3, isovalues, iso);
    this.rest?.setWallColours(indirect, Math.round(Math.sqrt(w.vertexCount / 5)) - 1);
    this.walls.perVertex(4, null);
  }

  #restReset() {
    this.rest?.reset();
    this.surface.perVertex(4, null);
    this.walls.perVertex(4, null);
  }

  /** True while the view at rest has paths to trace (hybrid mode). */
  restWorking() {
    return !!this.rest && this.settings.mode === 'hybrid' && this.rest.ready() && this.rest.passes < this.restPaths;
  }

  /** Light points averaged into the shown image so far (the current set's ready points while the
   * first set is still being drawn). */
  samplesShown() {
    return this.frames ? this.frames * this.lightPoints.length : this.pointsReady;
  }

  /** True while a resting view still has work: shadows to draw or light sets to average. */
  refining() {
    if (!this.floatTargets) return this.pointsReady < this.lightPoints.length;
    return this.frames < this.maxFrames;
  }

  /** True once the shown image holds at least one whole light set. */
  complete() { return this.floatTargets ? this.frames > 0 : this.pointsReady >= this.lightPoints.length; }

  /** Draw the shadow faces of up to `count` more light points of the current set. */
  refineShadows(count) {
    const end = Math.min(this.pointsReady + count, this.lightPoints.length);
    if (end <= this.pointsReady) return;
    this.shadows.draw(this.surface, this.lightPoints, this.pointsReady, end);
    this.pointsReady = end;
  }

  #bindLightUniforms(u) {
    this.shadows.bind(u, this.scene.light, this.lightPoints, this.pointsReady);
  }

  /**
   * One frame of work: draw up to `pointsPerFrame` more shadow points, then, when the current
   * light set is whole (or nothing is averaged yet), shade a frame and fold it into the running
   * mean; show the mean. A camera, size or setting unlike the mean's restarts it.
   * @param {{eye, target, up, fovy}} camera
   * @param {number} [pointsPerFrame]  shadow points drawn per call (6 depth faces each)
   * @param {{atRest?: boolean}} [options]  whether the view rests (then a band of at-rest paths is
   *   traced after the frame; each refresh of their shown estimate restarts the running mean)
   */
  step(camera, pointsPerFrame = 4, { atRest = false } = {}) {
    this.lastCamera = camera;
    const key = JSON.stringify([camera, this.canvas.width, this.canvas.height, this.settings, this.version]);
    const moved = key !== this.accumKey;
    if (moved) { this.accumKey = key; this.frames = 0; }
    if (!this.floatTargets) {
      this.refineShadows(pointsPerFrame);
      this.#shade(camera, null, [0, 0]);
      return;
    }
    const acc = this.accumulation;
    const before = acc.targets;
    const t = acc.ensure(this.canvas.width, this.canvas.height);
    if (t !== before) this.frames = 0;
    if (this.frames > 0 && this.pointsReady >= this.lightPoints.length && this.frames < this.maxFrames) {
      this.#useLightSet(this.setIndex + 1);  // fresh stratified points for the next frame
    }
    this.refineShadows(pointsPerFrame);
    const whole = this.pointsReady >= this.lightPoints.length;
    if (this.frames < this.maxFrames && (whole || this.frames === 0)) {
      // Sub-pixel jitter after the first frame: the mean antialiases edges as it converges.
      const j = this.frames ? [halton(this.frames, 2) - 0.5, halton(this.frames, 3) - 0.5] : [0, 0];
      this.#shade(camera, t.fbos[0], j);
      acc.accumulate(whole ? 1 / (this.frames + 1) : 1);
      if (whole) this.frames++;
    }
    this.present();
    // Paths only in frames the camera did not move in: an orbit keeps them but costs no frame time.
    if (atRest && !moved && this.restWorking() && this.rest.work(this.indirect, this.restPaths)) this.version++;
  }

  /** Drop the running mean: the next step shades it anew. */
  restart() { this.frames = 0; }

  /** Wait for the GPU to finish what was sent (for timings). */
  finish() {
    const px = new Uint8Array(4);
    this.gl.readPixels(0, 0, 1, 1, this.gl.RGBA, this.gl.UNSIGNED_BYTE, px);  // stalls until done
  }

  /** Show the running mean on the canvas (cheap: one full-screen pass). */
  present() {
    if (!this.floatTargets) {
      if (this.lastCamera) this.#shade(this.lastCamera, null, [0, 0]);
      return;
    }
    this.accumulation.present(this.settings.mode !== 'local', this.settings.exposure);
  }

  /** Draw the scene once with the camera, into `fbo` (linear, coverage in alpha) or the canvas
   * (tone mapped) when fbo is null; `jitter` in pixels. */
  #shade(camera, fbo, jitter) {
    const gl = this.gl;
    const canvas = this.canvas;
    const { lo, hi } = this.bounds();
    const diag = length(sub(hi, lo));
    const dist = length(sub(camera.eye, camera.target));
    const near = Math.max(dist - 2 * diag, dist * 0.01, 1e-4 * diag);
    const far = dist + 2 * diag;
    const proj = perspective(camera.fovy, canvas.width / canvas.height, near, far);
    this.viewProj = multiply(proj, lookAt(camera.eye, camera.target, camera.up));
    const vp = this.viewProj.slice();
    const [jx, jy] = [2 * jitter[0] / canvas.width, 2 * jitter[1] / canvas.height];
    for (let c = 0; c < 4; c++) { vp[c * 4] += jx * vp[c * 4 + 3]; vp[c * 4 + 1] += jy * vp[c * 4 + 3]; }

    gl.bindFramebuffer(gl.FRAMEBUFFER, fbo);
    gl.viewport(0, 0, canvas.width, canvas.height);
    if (fbo) gl.clearColor(0, 0, 0, 0); else gl.clearColor(...BACKGROUND, 1);
    gl.clearDepth(1);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    gl.enable(gl.DEPTH_TEST);
    gl.disable(gl.CULL_FACE);
    gl.disable(gl.BLEND);

    const s = this.settings;
    const m = this.scene.material;
    const use = ({ program, u }) => {
      gl.useProgram(program);
      this.#bindLightUniforms(u);
      gl.activeTexture(gl.TEXTURE1);
      gl.bindTexture(gl.TEXTURE_3D, this.indirect.gridTotal);
      gl.uniform1i(u.uGridTotal, 1);
      this.indirect.bind(u);
      gl.uniformMatrix4fv(u.uViewProj, false, vp);
      gl.uniform3fv(u.uEye, camera.eye);
      gl.uniform1i(u.uMode, { local: 0, grid: 1, hybrid: 2 }[s.mode]);
      gl.uniform1i(u.uSpecular, s.specular ? 1 : 0);
      gl.uniform1i(u.uToneHere, fbo ? 0 : 1);
      gl.uniform1f(u.uExposure, s.exposure);
      gl.uniform3fv(u.uAlbedo, m.albedo);
      gl.uniform3fv(u.uTrans, m.transmission);
      gl.uniform1f(u.uKs, m.specular);
      gl.uniform1f(u.uShin, m.shininess);
      gl.uniform1f(u.uSolidSign, this.scene.solidSign);
      return u;
    };

    const u = use(this.sceneProg);
    // At rest in hybrid mode, once a pass is in: the traced indirect light per vertex.
    const rest = s.mode === 'hybrid' ? this.rest?.shown() : null;
    gl.uniform1i(u.uRest, rest ? 1 : 0);
    gl.uniform1f(u.uRestScale, rest ? rest.scale : 0);
    gl.uniform1i(u.uKind, 0);
    if (rest) this.surface.perVertex(4, rest.buffer, 0);
    this.surface.draw();
    if (s.walls) {
      gl.uniform1i(u.uKind, 1);
      if (rest) this.walls.perVertex(4, rest.buffer, rest.objectStarts);
      this.walls.draw();
      gl.uniform1i(u.uKind, 2);
      gl.uniform1i(u.uRest, 0);
      gl.enable(gl.POLYGON_OFFSET_FILL);
      gl.polygonOffset(-1, -1);
      this.light.draw();
      gl.disable(gl.POLYGON_OFFSET_FILL);
    }
    if (rest) { this.surface.perVertex(4, null); this.walls.perVertex(4, null); }
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
  }

  /**
   * Live direct light (no specular) at world points: the mean over `sets` light sets of the
   * shaded area light with their shadows, as the resting view converges to.
   * @param {Float32Array} positions  n*3 world xyz
   * @param {Float32Array} normals    n*3 unit normals (the side to light)
   * @param {{albedo: number[], transmission: number[]}} material
   * @param {{sets?: number, onSurface?: boolean}} [options]  light sets averaged (MAX_LIGHT_POINTS
   *   points each; default as a resting view); whether the points lie on the isosurface (shadow
   *   lookups offset along the normal, as the view does there) or on a wall (no offset)
   * @returns {Float32Array} n*3 radiance, W/(sr m^2)
   */
  readDirectAt(positions, normals, material, { sets = this.maxFrames, onSurface = true } = {}) {
    // The shown set, if already averaged into the image, must not be averaged twice.
    if (!this.floatTargets) throw new WebGLUnavailableError('float render targets (EXT_color_buffer_float) are missing');
    const shownSet = this.setIndex + (this.frames > 0 && this.pointsReady >= this.lightPoints.length ? 1 : 0);
    const n = positions.length / 3;
    const sum = new Float64Array(n * 3);
    probePoints(this.gl, this.probeProg, positions, normals, sets, (gl, u, k) => {
      this.#useLightSet(k);
      this.refineShadows(this.lightPoints.length);
      gl.useProgram(this.probeProg.program);
      this.#bindLightUniforms(u);
      gl.uniform3fv(u.uAlbedo, material.albedo);
      gl.uniform3fv(u.uTrans, material.transmission);
      gl.uniform1f(u.uAcne, onSurface ? 1 : 0);
    }, (rgba) => {
      for (let i = 0; i < n; i++) for (let c = 0; c < 3; c++) sum[i * 3 + c] += rgba[i * 4 + c];
    });
    this.#useLightSet(shownSet);  // its shadows are redrawn by the next frames
    const out = new Float32Array(n * 3);
    for (let i = 0; i < n * 3; i++) out[i] = sum[i] / sets;
    return out;
  }

  /**
   * The hybrid view's indirect light at world points, as the surface's shader computes it: the
   * ambient cubes of the levels bracketing the drawn surface's isovalue (setLevelIsovalue), or the
   * grid's indirect part for a file without them.
   * @param {Float32Array} positions  n*3 world xyz
   * @param {Float32Array} normals    n*3 unit normals, out of the region f > iso
   * @returns {Float32Array} n*3 radiance, W/(sr m^2)
   */
  readIndirectAt(positions, normals) {
    const n = positions.length / 3;
    const out = new Float32Array(n * 3);
    if (!this.floatTargets) throw new WebGLUnavailableError('float render targets (EXT_color_buffer_float) are missing');
    probePoints(this.gl, this.indirectProbeProg, positions, normals, 1, (gl, u) => this.indirect.bind(u), (rgba) => {
      for (let i = 0; i < n; i++) for (let c = 0; c < 3; c++) out[i * 3 + c] = rgba[i * 4 + c];
    });
    return out;
  }
}


/**
 * The walls' vertex colours at isovalue `iso` from `levels` (L blocks of `n` floats, one per baked
 * isovalue, ascending): the monotone cubic in value of worker/ruler/shade.py `wall_colours_at` (Hermite,
 * slopes by Fritsch-Butland's weighted harmonic mean, zero where the secants differ in sign, the
 * secant at either end), clamped at the ends; two levels mix linearly.
 * @param {Float32Array} levels
 * @param {number} n
 * @param {ArrayLike<number>} isovalues
 * @param {number} iso
 * @returns {Float32Array}
 */
export function wallColoursAt(levels, n, isovalues, iso) {
  const L = isovalues.length;
  const out = new Float32Array(n);
  if (L < 2) {
    out.set(levels.subarray(0, n));
    return out;
  }
  let l = 0;
  while (l < L - 2 && iso > isovalues[l + 1]) l++;
  const h = isovalues[l + 1] - isovalues[l] || 1;
  const t = Math.min(Math.max((iso - isovalues[l]) / h, 0), 1);
  const t2 = t * t, t3 = t2 * t;
  const a = 2 * t3 - 3 * t2 + 1, b = t3 - 2 * t2 + t, c = -2 * t3 + 3 * t2, d = t3 - t2;
  const gap = (j) => isovalues[j + 1] - isovalues[j] || 1;
  const slope = (k, i) => {
    const y = (j) => levels[j * n + i];
    if (k === 0) return (y(1) - y(0)) / gap(0);
    if (k === L - 1) return (y(L - 1) - y(L - 2)) / gap(L - 2);
    const h0 = isovalues[k] - isovalues[k - 1], h1 = isovalues[k + 1] - isovalues[k];
    const d0 = (y(k) - y(k - 1)) / gap(k - 1), d1 = (y(k + 1) - y(k)) / gap(k);
    if (!(d0 * d1 > 0)) return 0;
    const w0 = 2 * h1 + h0, w1 = h1 + 2 * h0;
    return (w0 + w1) / (w0 / d0 + w1 / d1);
  };
  for (let i = 0; i < n; i++) {
    out[i] = a * levels[l * n + i] + b * h * slope(l, i) + c * levels[(l + 1) * n + i] + d * h * slope(l + 1, i);
  }
  return out;
}
