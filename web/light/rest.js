// The view at rest converges: per vertex of the surface and of the walls, paths of K bounces are
// traced on the GPU (rest.glsl.js), the live direct light by next-event estimation at
// every hit and the baked light (the per-level ambient cubes, the walls' colours) read only where
// a path ends. The estimate lives per vertex, so orbiting keeps it; a new mesh, isovalue or grid
// starts it anew. Each pass adds one path per surface start (the mean of WALL_PATHS_PER_PASS per
// wall start) to float targets holding the sum and the sum of squares of the estimate (one texel
// per start), in bands of rows so a frame stays short on a renderer that rasterises on the CPU.
// The same estimator as worker/ruler/rest.py (the tests hold the two equal). Radiance W/(sr m^2),
// positions world xyz.

import { TEXTURE_WIDTH, flattenBvh } from './bvh.js';
import { compile } from '../gl/programs.js';
import { QUAD_VS } from './passes.glsl.js';
import { MAX_BOUNCES, REST_FS } from './rest.glsl.js';

/** Start texels per row of the start and estimate textures, at least (a row is the least band
 * of work: 256 paths take 15-35 ms on SwiftShader); wider for meshes over 2M vertices. */
export const START_WIDTH = 256;
const MAX_START_ROWS = 8192;
/** Bounces a path makes before it reads the baked light, unless the page says (?bounces=K). */
export const DEFAULT_BOUNCES = 3;
/** Paths per wall vertex per pass: from a wall a path's estimate spreads far more than from the
 * object (what it meets in full light is mostly the object's top right under the light), and
 * the walls' mesh is small, so 16 per pass take them to about 1.2 % after 1024 passes
 * (docs/accuracy.md, "At rest"). */
export const WALL_PATHS_PER_PASS = 16;
/** Passes before the estimate is shown: below about 64 paths per vertex the at-rest view is
 * noisier than the baked one (head 9.5 % after 16 paths, 4.4 % after 64, baked 4.8 %;
 * docs/accuracy.md), so until then the surfaces keep the baked light (?restShownFrom=N). */
export const MIN_SHOWN_PASSES = 64;
/** Paths per vertex a view at rest traces on a GPU unless the page says (?paths=N). */
export const DEFAULT_REST_PATHS = 1024;

/**
 * Paths per vertex the view at rest traces, 0 for none: `asked` where the page gives it
 * (?paths=N; 0 turns the paths off anywhere), else DEFAULT_REST_PATHS, except on a renderer that
 * rasterises on the CPU (SwiftShader, llvmpipe), where a pass over 10^5 vertices takes seconds
 * of the CPU the page needs: there none unless asked.
 * @param {number|null} asked  the page's ?paths=N, null (or NaN) where not given
 * @param {boolean} softwareGpu
 */
export function restPathsFor(asked, softwareGpu) {
  if (asked != null && Number.isFinite(asked) && asked >= 0) return Math.floor(asked);
  return softwareGpu ? 0 : DEFAULT_REST_PATHS;
}

/** Milliseconds of path work a frame aims at (the band of rows grows or shrinks to it). */
const FRAME_BUDGET_MS = 30;
/** The shown estimate is refreshed once the passes grow by this factor (each refresh restarts
 * the direct light's running mean, so not on every pass). */
const REFRESH_GROWTH = 1.25;
/** Offset of the wall starts into the walls' interior, as worker/scene.py WALL_INSET. */
const WALL_INSET = 1e-4;

const LUMINANCE = [0.2126, 0.7152, 0.0722];

function floatTexture(gl, width, height, data = null) {
  const t = gl.createTexture();
  gl.bindTexture(gl.TEXTURE_2D, t);
  gl.texStorage2D(gl.TEXTURE_2D, 1, gl.RGBA32F, width, height);
  if (data) gl.texSubImage2D(gl.TEXTURE_2D, 0, 0, 0, width, height, gl.RGBA, gl.FLOAT, data);
  gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
  gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
  return t;
}

/**
 * The walls' starts: every vertex of the walls' mesh (worker/scene.py wall_points: per wall k,
 * (cells + 1)^2 vertices, index k (cells + 1)^2 + i (cells + 1) + j at (s, t) = (i, j) / cells),
 * moved WALL_INSET into the wall, with its inward normal.
 * @param {object[]} walls  the scene's quads {corner, u, v, normal, albedo}
 * @param {number} cells
 */
export function wallStarts(walls, cells) {
  const r1 = cells + 1;
  const n = walls.length * r1 * r1;
  const positions = new Float32Array(n * 3), normals = new Float32Array(n * 3), kind = new Float32Array(n);
  const inset = (x) => Math.min(Math.max(x, WALL_INSET), 1 - WALL_INSET);
  walls.forEach((w, k) => {
    for (let i = 0; i < r1; i++) {
      for (let j = 0; j < r1; j++) {
        const v = k * r1 * r1 + i * r1 + j;
        const s = inset(i / cells), t = inset(j / cells);
        for (let a = 0; a < 3; a++) {
          positions[3 * v + a] = w.corner[a] + s * w.u[a] + t * w.v[a];
          normals[3 * v + a] = w.normal[a];
        }
        kind[v] = k;
      }
    }
  });
  return { positions, normals, kind };
}

export class RestEstimate {
  /**
   * @param {WebGL2RenderingContext} gl  with EXT_color_buffer_float
   * @param {object} scene  readScene() output (light, material)
   * @param {object} sceneJson  the bake's scene (its walls: corner, u, v, normal, albedo)
   * @param {{bounces?: number, diagonal: number, shownFrom?: number}} options  K; the scene box's
   *   diagonal (the offset eps is 1e-5 of it, as TransportSettings.eps); passes before the
   *   estimate is shown (MIN_SHOWN_PASSES, or all of them where the paths stop sooner)
   */
  constructor(gl, scene, sceneJson, { bounces = DEFAULT_BOUNCES, diagonal, shownFrom = MIN_SHOWN_PASSES }) {
    this.gl = gl;
    this.scene = scene;
    this.bounces = Math.max(1, Math.min(MAX_BOUNCES, Math.round(bounces)));
    this.eps = 1e-5 * diagonal;
    this.shownFrom = Math.max(1, Math.round(Number.isFinite(shownFrom) ? shownFrom : MIN_SHOWN_PASSES));
    this.walls = (sceneJson?.walls ?? []).slice(0, 5);
    this.prog = compile(gl, QUAD_VS, REST_FS);
    this.quadVao = gl.createVertexArray();
    this.mesh = null;          // the object's mesh {positions, normals, indices} or a way to get it
    this.wallCells = 0;
    this.wallColours = null;   // the walls' cache: their baked indirect colours per vertex
    this.targets = null;
    this.bvh = null;
    this.built = null;         // the BVH's flattened textures once built (bvh-worker.js)
    this.buildId = 0;          // the build the estimate waits for (later ones supersede it)
    this.building = false;
    this.passes = 0;           // whole passes in the targets
    this.row = 0;              // the next band's first row of the pass under way
    this.rowsPerFrame = 4;
    this.shownPasses = 0;      // passes in the shown estimate (the pack buffer)
    this.passMs = null;        // the last whole pass, ms of path work
    this.passWork = 0;
    this.version = 0;          // bumped when the shown estimate changes
  }

  /**
   * A new surface: `parts` as Renderer.setSurfaceParts takes them (CPU vertices, copied here, as
   * their buffers go back to the workers), or `readList` for a triangle list made on the GPU
   * (read back when the paths start). Starts the estimate anew.
   */
  setSurface(parts, readList = null) {
    if (readList) this.mesh = { readList };
    else {
      let nv = 0, ni = 0;
      for (const m of parts) { nv += m.vertexCount ?? m.positions.length / 3; ni += m.indices.length; }
      const positions = new Float32Array(nv * 3), normals = new Float32Array(nv * 3), indices = new Uint32Array(ni);
      let v0 = 0, i0 = 0;
      for (const m of parts) {
        const n = m.vertexCount ?? m.positions.length / 3;
        positions.set(m.positions.subarray(0, 3 * n), 3 * v0);
        normals.set(m.normals.subarray(0, 3 * n), 3 * v0);
        for (let i = 0; i < m.indices.length; i++) indices[i0 + i] = m.indices[i] + v0;
        v0 += n;
        i0 += m.indices.length;
      }
      this.mesh = { positions, normals: this.#outward(normals), indices };
    }
    this.#drop();
  }

  // The object's vertex normals out of its solid side, as the surface's shader turns them
  // (uSolidSign: scene.solid 'below' flips them), in place.
  #outward(normals) {
    if (this.scene.solidSign === -1) for (let i = 0; i < normals.length; i++) normals[i] = -normals[i];
    return normals;
  }

  /** The walls' baked indirect colours at the current isovalue (the page's wall colours, n*3),
   * the cache at wall hits; `cells` per wall edge of their mesh. Starts the estimate anew. */
  setWallColours(colours, cells) {
    this.wallColours = colours;
    this.wallCells = cells;
    this.#drop();
  }

  /** Start anew (the baked light changed: a newer grid, another isovalue). */
  reset() { this.#drop(); }

  #drop() {
    const gl = this.gl;
    if (this.targets) {
      for (const t of this.targets.textures) gl.deleteTexture(t);
      for (const f of this.targets.fbos) gl.deleteFramebuffer(f);
      gl.deleteBuffer(this.targets.pack);
    }
    if (this.bvh) for (const t of this.bvh.textures) gl.deleteTexture(t);
    this.targets = null;
    this.bvh = null;
    this.built = null;
    this.building = false;
    this.buildId++;
    this.passes = 0;
    this.row = 0;
    this.shownPasses = 0;
    this.version++;
  }

  /** Starts on the object (its vertices first in the targets) and on the walls. */
  get objectStarts() { return this.targets?.objectStarts ?? 0; }
  get wallStartCount() { return this.targets?.wallStarts ?? 0; }

  /** True while there is something to trace. */
  ready() { return !!this.mesh && !!this.wallColours; }

  /** The pack buffer holding the shown sums (vec4 per start: rgb sum, passes) and the scale
   * 1 / passes that makes them a mean, or null before the first pass. */
  shown() {
    if (!this.targets || !this.shownPasses) return null;
    return { buffer: this.targets.pack, scale: 1 / this.shownPasses, objectStarts: this.targets.objectStarts };
  }

  // Build the mesh's BVH in a worker (here where none starts); work() goes on once it is in.
  #build() {
    if (this.mesh.readList) {
      // A triangle list made on the GPU: every corner is a start, as it is a vertex when drawn.
      const { positions, normals } = this.mesh.readList();
      const indices = new Uint32Array(positions.length / 3);
      for (let i = 0; i < indices.length; i++) indices[i] = i;
      this.mesh = { positions, normals: this.#outward(Float32Array.from(normals)), indices };
    }
    const { positions, normals, indices } = this.mesh;
    const id = this.buildId;
    this.building = true;
    if (this.builder === undefined) {
      try {
        this.builder = new Worker(new URL('./bvh-worker.js', import.meta.url), { type: 'module' });
        this.builder.onmessage = (e) => this.#built(e.data);
        this.builder.onerror = (e) => { e.preventDefault?.(); this.builder = null; this.building = false; };
      } catch {
        this.builder = null;
      }
    }
    if (!this.builder) {
      const t0 = performance.now();
      this.#built({ id, flat: flattenBvh(positions, normals, indices), ms: performance.now() - t0 });
      return;
    }
    this.builder.postMessage({ id, positions: positions.slice(), normals: normals.slice(), indices: indices.slice() });
  }

  #built({ id, flat, ms }) {
    if (id !== this.buildId) return;  // a mesh since replaced
    this.built = flat;
    this.bvhMs = ms;
    this.building = false;
  }

  // Textures of the starts, the BVH, the walls' cache and the two pairs of estimate targets.
  #prepare(indirect) {
    const gl = this.gl;
    const { positions, normals } = this.mesh;
    const flat = this.built;
    const tex = (part) => floatTexture(gl, TEXTURE_WIDTH, part.height, part.data);
    this.bvh = { flat, textures: [tex(flat.nodes), tex(flat.corners), tex(flat.normals)] };

    const nObject = positions.length / 3;
    const walls = wallStarts(this.walls, this.wallCells);
    const nWall = walls.kind.length;
    const n = nObject + nWall;
    const W = START_WIDTH * Math.ceil(n / (START_WIDTH * MAX_START_ROWS) || 1), H = Math.max(1, Math.ceil(n / W));
    const pos = new Float32Array(W * H * 4), nrm = new Float32Array(W * H * 4);
    for (let i = 0; i < nObject; i++) {
      for (let a = 0; a < 3; a++) { pos[4 * i + a] = positions[3 * i + a]; nrm[4 * i + a] = normals[3 * i + a]; }
      pos[4 * i + 3] = -1;
    }
    for (let i = 0; i < nWall; i++) {
      const j = nObject + i;
      for (let a = 0; a < 3; a++) { pos[4 * j + a] = walls.positions[3 * i + a]; nrm[4 * j + a] = walls.normals[3 * i + a]; }
      pos[4 * j + 3] = walls.kind[i];
    }
    const cache = new Float32Array(Math.max(1, Math.ceil(nWall / TEXTURE_WIDTH)) * TEXTURE_WIDTH * 4);
    for (let i = 0; i < nWall; i++) for (let c = 0; c < 3; c++) cache[4 * i + c] = this.wallColours[3 * i + c];
    const textures = [floatTexture(gl, W, H, pos), floatTexture(gl, W, H, nrm),
      floatTexture(gl, TEXTURE_WIDTH, cache.length / 4 / TEXTURE_WIDTH, cache)];
    // Two pairs (sum, sum of squares): a pass reads one and writes the other, band by band.
    const sums = [0, 1, 2, 3].map(() => floatTexture(gl, W, H));
    textures.push(...sums);
    const fbos = [0, 1].map((p) => {
      const f = gl.createFramebuffer();
      gl.bindFramebuffer(gl.FRAMEBUFFER, f);
      gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, sums[2 * p], 0);
      gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT1, gl.TEXTURE_2D, sums[2 * p + 1], 0);
      gl.drawBuffers([gl.COLOR_ATTACHMENT0, gl.COLOR_ATTACHMENT1]);
      gl.clearBufferfv(gl.COLOR, 0, [0, 0, 0, 0]);
      gl.clearBufferfv(gl.COLOR, 1, [0, 0, 0, 0]);
      return f;
    });
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    const pack = gl.createBuffer();
    gl.bindBuffer(gl.PIXEL_PACK_BUFFER, pack);
    gl.bufferData(gl.PIXEL_PACK_BUFFER, W * H * 16, gl.DYNAMIC_READ);
    gl.bindBuffer(gl.PIXEL_PACK_BUFFER, null);
    this.targets = { W, H, textures, sums, fbos, pack, current: 0, objectStarts: nObject, wallStarts: nWall, starts: n };
    this.indirect = indirect;
  }

  /**
   * One frame's share of path work: a band of rows of the pass under way, sized so the frame
   * stays near FRAME_BUDGET_MS. Returns true when a pass completed and the shown estimate changed.
   * @param {import('./indirect.js').IndirectLight} indirect  the baked light the cache reads
   * @param {number} maxPasses  passes after which the estimate stops
   */
  work(indirect, maxPasses) {
    if (!this.ready() || this.passes >= maxPasses) return false;
    const gl = this.gl;
    if (!this.targets) {
      if (!this.built) {
        if (!this.building) this.#build();
        if (!this.built) return false;
      }
      this.#prepare(indirect);
    }
    const t = this.targets;
    const rows = Math.min(this.rowsPerFrame, t.H - this.row);
    const t0 = performance.now();
    gl.bindFramebuffer(gl.FRAMEBUFFER, t.fbos[1 - t.current]);
    gl.viewport(0, 0, t.W, t.H);
    gl.enable(gl.SCISSOR_TEST);
    gl.scissor(0, this.row, t.W, rows);
    gl.disable(gl.DEPTH_TEST);
    gl.disable(gl.BLEND);
    const { program, u } = this.prog;
    gl.useProgram(program);
    indirect.bind(u);
    const units = [t.textures[0], t.textures[1], t.sums[2 * t.current], t.sums[2 * t.current + 1],
      ...this.bvh.textures, t.textures[2]];
    ['uStartPos', 'uStartNormal', 'uPrevSum', 'uPrevSq', 'uNodes', 'uCorners', 'uNormals', 'uWallCache'].forEach((name, i) => {
      gl.activeTexture(gl.TEXTURE5 + i);
      gl.bindTexture(gl.TEXTURE_2D, units[i]);
      gl.uniform1i(u[name], 5 + i);
    });
    const L = this.scene.light;
    gl.uniform1i(u.uStarts, t.starts);
    gl.uniform1i(u.uStartWidth, t.W);
    gl.uniform1i(u.uPass, this.passes);
    gl.uniform1i(u.uBounces, this.bounces);
    gl.uniform1i(u.uTriangles, this.bvh.flat.triangleCount);
    gl.uniform1i(u.uNodeCount, this.bvh.flat.nodeCount);
    gl.uniform1i(u.uWallCells, this.wallCells);
    gl.uniform1i(u.uWallPaths, WALL_PATHS_PER_PASS);
    gl.uniform3fv(u.uObjectAlbedo, this.scene.material.albedo);
    const wallVec = (key) => new Float32Array(this.walls.flatMap((w) => w[key].map(Number)).concat(Array(15).fill(0)).slice(0, 15));
    gl.uniform3fv(u.uWallCorner, wallVec('corner'));
    gl.uniform3fv(u.uWallU, wallVec('u'));
    gl.uniform3fv(u.uWallV, wallVec('v'));
    gl.uniform3fv(u.uWallN, wallVec('normal'));
    gl.uniform3fv(u.uWallAlbedo, wallVec('albedo'));
    gl.uniform3fv(u.uLightCorner, L.corner);
    gl.uniform3fv(u.uLightU, L.edgeU);
    gl.uniform3fv(u.uLightV, L.edgeV);
    gl.uniform3fv(u.uLightN, L.normal);
    gl.uniform3fv(u.uLe, L.radiance);
    gl.uniform1f(u.uLightArea, L.area);
    gl.uniform1f(u.uEps, this.eps);
    gl.bindVertexArray(this.quadVao);
    gl.drawArrays(gl.TRIANGLES, 0, 3);
    gl.bindVertexArray(null);
    gl.disable(gl.SCISSOR_TEST);
    // Wait for the band (a pixel read stalls until it is done): the band size follows its cost.
    const px = new Float32Array(4);
    gl.readPixels(0, this.row, 1, 1, gl.RGBA, gl.FLOAT, px);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    const ms = performance.now() - t0;
    this.passWork += ms;
    const perRow = ms / rows;
    this.rowsPerFrame = Math.max(1, Math.min(t.H, Math.floor(FRAME_BUDGET_MS / Math.max(perRow, 1e-3))));
    this.row += rows;
    if (this.row < t.H) return false;
    this.row = 0;
    t.current = 1 - t.current;
    this.passes++;
    this.passMs = this.passWork;
    this.passWork = 0;
    // Shown from shownFrom passes on (or at the last, where the paths stop sooner): before, the
    // surfaces keep the baked light, which errs less than so few paths.
    if (this.passes < Math.min(this.shownFrom, maxPasses)) return false;
    if (!this.shownPasses || this.passes >= REFRESH_GROWTH * this.shownPasses || this.passes >= maxPasses) {
      this.#refreshShown();
      return true;
    }
    return false;
  }

  // Copy the current sums into the pack buffer the surfaces read as a vertex attribute.
  #refreshShown() {
    const gl = this.gl;
    const t = this.targets;
    gl.bindFramebuffer(gl.READ_FRAMEBUFFER, t.fbos[t.current]);
    gl.readBuffer(gl.COLOR_ATTACHMENT0);
    gl.bindBuffer(gl.PIXEL_PACK_BUFFER, t.pack);
    gl.readPixels(0, 0, t.W, t.H, gl.RGBA, gl.FLOAT, 0);
    gl.bindBuffer(gl.PIXEL_PACK_BUFFER, null);
    gl.bindFramebuffer(gl.READ_FRAMEBUFFER, null);
    this.shownPasses = this.passes;
    this.version++;
  }

  /** The sums and sums of squares of every start (W*H*4 floats each), read back. */
  #readSums() {
    const gl = this.gl;
    const t = this.targets;
    const out = [0, 1].map((a) => {
      const data = new Float32Array(t.W * t.H * 4);
      gl.bindFramebuffer(gl.READ_FRAMEBUFFER, t.fbos[t.current]);
      gl.readBuffer(gl.COLOR_ATTACHMENT0 + a);
      gl.readPixels(0, 0, t.W, t.H, gl.RGBA, gl.FLOAT, data);
      return data;
    });
    gl.readBuffer(gl.COLOR_ATTACHMENT0);
    gl.bindFramebuffer(gl.READ_FRAMEBUFFER, null);
    return out;
  }

  /**
   * The estimate per start, for the object and the walls: start positions (world xyz), mean
   * indirect radiance RGB and its standard error (W/(sr m^2)), passes so far and the paths per
   * wall vertex (WALL_PATHS_PER_PASS a pass); null before the first pass.
   */
  read() {
    if (!this.targets || !this.passes) return null;
    const [sum, sq] = this.#readSums();
    const N = this.passes;
    const t = this.targets;
    const starts = this.#startPositions();
    const slice = (first, count) => {
      const mean = new Float32Array(count * 3), stderr = new Float32Array(count * 3);
      for (let i = 0; i < count; i++) {
        for (let c = 0; c < 3; c++) {
          const m = sum[4 * (first + i) + c] / N;
          mean[3 * i + c] = m;
          stderr[3 * i + c] = N > 1 ? Math.sqrt(Math.max(sq[4 * (first + i) + c] - N * m * m, 0) / (N - 1) / N) : NaN;
        }
      }
      return { positions: starts.subarray(3 * first, 3 * (first + count)), mean, stderr };
    };
    return { passes: N, bounces: this.bounces, wallPaths: N * WALL_PATHS_PER_PASS,
      object: slice(0, t.objectStarts), walls: slice(t.objectStarts, t.wallStarts) };
  }

  #startPositions() {
    const t = this.targets;
    const out = new Float32Array(t.starts * 3);
    out.set(this.mesh.positions.subarray(0, 3 * t.objectStarts));
    out.set(wallStarts(this.walls, this.wallCells).positions, 3 * t.objectStarts);
    return out;
  }

  /**
   * The noise left: the relative standard error of the object's mean luminance over its starts
   * (paths independent across starts), from the running variance; null before two passes.
   */
  noise() {
    if (!this.targets || this.passes < 2) return null;
    const [sum, sq] = this.#readSums();
    const N = this.passes, n = this.targets.objectStarts;
    let mean = 0, variance = 0;
    for (let i = 0; i < n; i++) {
      const lum = LUMINANCE.reduce((s, w, c) => s + w * sum[4 * i + c], 0) / N;
      mean += lum;
      variance += Math.max(sq[4 * i + 3] - N * lum * lum, 0) / (N - 1) / N;
    }
    return mean > 0 ? Math.sqrt(variance) / mean : null;
  }

  /** The readout: paths per vertex so far (the walls' WALL_PATHS_PER_PASS a pass) and the noise
   * left (refreshed with the shown estimate). */
  readout() {
    if (!this.passes) return '–';
    if (this.noiseVersion !== this.version) { this.noiseVersion = this.version; this.noiseLeft = this.noise(); }
    const noise = this.noiseLeft == null ? '' : `, noise ${(100 * this.noiseLeft).toFixed(2)} %`;
    return `${this.passes} (walls ${this.passes * WALL_PATHS_PER_PASS})${noise}`;
  }

  /** What the readout and the test hook show. */
  state() {
    return {
      bounces: this.bounces, passes: this.passes, shownPasses: this.shownPasses, passMs: this.passMs,
      wallPathsPerPass: WALL_PATHS_PER_PASS, wallPaths: this.passes * WALL_PATHS_PER_PASS, shownFrom: this.shownFrom,
      rowsPerFrame: this.rowsPerFrame, bvhMs: this.bvhMs ?? null,
      starts: this.targets ? { object: this.targets.objectStarts, walls: this.targets.wallStarts } : null,
      triangles: this.bvh?.flat.triangleCount ?? null, bvhNodes: this.bvh?.flat.nodeCount ?? null,
      bvhDepth: this.bvh?.flat.depth ?? null,
    };
  }
}
