// The viewer's hook for tests and scripts, `window.illumgrid`: set the isovalue, mode, options and
// camera and wait for the view to settle; read the state, the frame as linear radiance, the live
// direct and the baked indirect light at points, and the at-rest estimate.

import { volumeNormals } from '../mc/volume.js';
import { transformPoint } from '../gl/math.js';
import { readFrame } from '../draw/frame.js';

/**
 * Install `window.illumgrid` over a running viewer.
 * @param {import('./controller.js').Controller} viewer
 */
export function installProbe(viewer) {
  const { canvas, camera, renderer, scene, data, extraction } = viewer;
  const { settled, converged, nextFrame } = viewer;
  window.illumgrid = {
    get isovalues() { return Array.from(viewer.isovalues); },
    /**
     * Set the isovalue; resolves once its surface is drawn with one whole light set, or with
     * `until: 'drawn'` after the first frame that shows it (as while sweeping).
     */
    setIsovalue(c, { until = 'settled' } = {}) {
      viewer.controls.setIsovalue(c);
      const done = extraction.whenShown(c);
      viewer.setIso(c);
      return done.then(until === 'drawn' ? nextFrame : settled);
    },
    /**
     * Mean time (ms) of `n` frames shaded from scratch at rest (shadows already drawn, none
     * added), the GPU finished: the cost of one frame of the current mode.
     */
    timeFrames(n = 10) {
      const view = camera.view();
      renderer.step(view, 0);
      renderer.finish();
      const t0 = performance.now();
      for (let i = 0; i < n; i++) { renderer.restart(); renderer.step(view, 0); }
      renderer.finish();
      const ms = (performance.now() - t0) / n;
      viewer.requestDraw();
      return ms;
    },
    setMode(m) {
      if (!['grid', 'hybrid', 'local'].includes(m)) throw new RangeError(`mode ${m} is not grid, hybrid or local`);
      viewer.controls.setMode(m);
      renderer.settings.mode = m;
      renderer.setWallIsovalue(viewer.iso, viewer.isovalues);
      return settled();
    },
    setOptions({ specular, walls, exposureEv } = {}) {
      viewer.controls.setOptions({ specular, walls, exposureEv });
      if (specular !== undefined) renderer.settings.specular = specular;
      if (walls !== undefined) renderer.settings.walls = walls;
      if (exposureEv !== undefined) renderer.settings.exposure = viewer.base * 2 ** exposureEv;
      return settled();
    },
    /** Camera angles in radians about the box centre; distance in world units. */
    setCamera({ azimuth, elevation, distance } = {}) {
      if (azimuth !== undefined) camera.azimuth = azimuth;
      if (elevation !== undefined) camera.elevation = elevation;
      if (distance !== undefined) camera.distance = distance;
      return settled();
    },
    resetView() { camera.reset(); return settled(); },
    /** Canvas CSS-pixel coordinates [x, y] of world points (array of [x, y, z]). */
    project(points) {
      const m = renderer.viewProj;
      return points.map((p) => {
        const c = transformPoint(m, p);
        return [(c[0] / c[3] * 0.5 + 0.5) * canvas.clientWidth, (0.5 - c[1] / c[3] * 0.5) * canvas.clientHeight];
      });
    },
    /**
     * Live direct light (no specular) at world points, averaged over the light sets a resting
     * view converges over: the area light reflected once, soft shadows of the surface included.
     * @param {number[]|Float32Array} positions  flat n*3 world xyz
     * @param {number[]|Float32Array} [normals]  flat n*3; default: out of the object (-grad of the volume, +grad for solid below)
     * @param {{albedo, transmission}} [material] default: the object's
     * @param {{sets?: number, onSurface?: boolean}} [options]  light sets of MAX_LIGHT_POINTS
     *   points (default: as the view); false onSurface for points on the walls
     * @returns {Float32Array} flat n*3 radiance W/(sr m^2)
     */
    readDirectAt(positions, normals = null, material = null, options = {}) {
      const p = Float32Array.from(positions);
      const n = normals ? Float32Array.from(normals) : volumeNormals(data.volume, p).map((x) => x * scene.solidSign);
      const out = renderer.readDirectAt(p, n, material ?? scene.material, options ?? {});
      viewer.requestDraw();
      return out;
    },
    /**
     * The hybrid view's indirect light at world points on the drawn surface, as its shader
     * computes it: the ambient cubes of the baked levels bracketing the surface's isovalue, or
     * the grid's indirect part for a file without them.
     * @param {number[]|Float32Array} positions  flat n*3 world xyz
     * @param {number[]|Float32Array} [normals]  flat n*3 unit, out of the object; default: -grad of the volume (+grad for solid below)
     * @returns {Float32Array} flat n*3 radiance W/(sr m^2)
     */
    readIndirectAt(positions, normals = null) {
      const p = Float32Array.from(positions);
      const n = normals ? Float32Array.from(normals) : volumeNormals(data.volume, p).map((x) => x * scene.solidSign);
      return renderer.readIndirectAt(p, n);
    },
    state() {
      const x = extraction;
      return {
        isovalue: viewer.iso, meshIsovalue: x.meshIso, triangles: x.triangles, mode: renderer.settings.mode,
        pointsReady: renderer.pointsReady, lightPoints: renderer.lightPoints.length,
        framesAveraged: renderer.frames, samplesShown: renderer.samplesShown(), refining: renderer.refining(),
        canvas: [canvas.width, canvas.height], ...x.timing,
        light: scene.light, material: scene.material, bounds: renderer.bounds(), frameMs: viewer.frameMs,
        levels: renderer.levelState(), vertices: x.vertices, gpu: renderer.gpuName, softwareGpu: renderer.softwareGpu,
        rest: renderer.rest?.state() ?? null,
        meshLevel: x.meshLevel, coarseFactor: x.coarse?.factor ?? 1, gridVersion: viewer.gridVersion,
        volume: {
          dims: data.volume.dims, encoding: data.volume.encoding, exact: data.volume.exact,
          sampleBytes: data.volume.data.BYTES_PER_ELEMENT, fitFactor: data.fit.factor, loadedDims: data.fit.dims,
        },
      };
    },
    /**
     * The view as linear radiance before exposure and tone mapping, the mean of the frames
     * averaged so far (await converged() first for the resting view): see web/draw/frame.js; rgb and
     * coverage as plain arrays, rows top to bottom.
     */
    readFrame() {
      const f = readFrame(renderer);
      return { ...f, rgb: Array.from(f.rgb), coverage: Array.from(f.coverage) };
    },
    /**
     * The at-rest estimate (web/light/rest.js) per start, or null before its first pass: {passes,
     * bounces, wallPaths (paths per wall vertex), object, walls}, each {positions (world xyz), mean, stderr (indirect RGB, W/(sr
     * m^2))} as flat plain arrays.
     */
    readRest() {
      const r = renderer.rest?.read();
      const plain = (p) => ({ positions: Array.from(p.positions), mean: Array.from(p.mean), stderr: Array.from(p.stderr) });
      return r && { passes: r.passes, bounces: r.bounces, wallPaths: r.wallPaths, object: plain(r.object), walls: plain(r.walls) };
    },
    /** Resolves once one whole light set is shown. */
    settled,
    /** Resolves once the resting view has averaged all its light sets. */
    converged,
  };
}
