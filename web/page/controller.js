// The viewer's controller: its state (the isovalue, the camera, the grid shown), the frame loop
// that draws on demand, the controls and the bake it follows. The surface comes from the
// extraction scheduler (extraction.js); the test hook is probe.js.

import { describeJob, fetchJob, jobIdFromLocation, loadGridFile } from './loader.js';
import { readScene, lightSamplePoints, seededRandom } from '../light/scene.js';
import { Renderer, OrbitCamera, WebGLUnavailableError, MAX_LIGHT_POINTS } from '../draw/render.js';
import {
  bindControls, bindOrbit, recentMean, setBakeProgress, setBakeWarnings, setErrorEstimate, setNote, setReadout, showFailure,
} from './ui.js';
import { saveScreenshot } from './screenshot.js';
import { bindRecord } from './record.js';
import { Extraction } from './extraction.js';
import { installProbe } from './probe.js';

const SHADOW_TRIANGLES_PER_FRAME = 4e6;  // triangles drawn into shadow maps per frame, at most

/** The exposure factor that puts the walls' (or grid's) mean luminance near the middle of the tone curve. */
export function exposureBase(data) {
  const src = data.walls?.total ?? null;
  let sum = 0;
  let n = 0;
  if (src && src.length) {
    for (let i = 0; i < src.length; i += 3) { sum += 0.2126 * src[i] + 0.7152 * src[i + 1] + 0.0722 * src[i + 2]; n++; }
  }
  const mean = n ? sum / n : 0;
  return mean > 0 ? 0.6 / mean : 1;
}

/** The first isovalue: the middle of the baked ones, else the frame's or the published view's. */
function firstIsovalue(isovalues, embed, view) {
  let iso = isovalues[Math.floor((isovalues.length - 1) / 2)] ?? isovalues[0];
  if (isovalues.length > 1) iso = 0.5 * (isovalues[Math.floor((isovalues.length - 1) / 2)] + isovalues[Math.ceil((isovalues.length - 1) / 2)]);
  if (embed?.isovalue != null) iso = embed.isovalue;
  if (view?.isovalue != null) iso = view.isovalue;
  return iso;
}

/**
 * Draw `data` (loader.js decodeJobData) on `canvas`; `embed`: the frame's messages (embed.js) or
 * null; `running`: {id, job} of a job still baking, whose newer grids replace the lighting as they
 * come; `view`: the first view of a published folder (cli/publish.py `PublishedView`) or null.
 */
export function start(canvas, data, embed = null, running = null, view = null) {
  const isovalues = data.isovalues.length ? data.isovalues : Float32Array.of(0.5);
  let renderer;
  let scene;
  try {
    scene = readScene(data.scene);
    const side = Math.round(Math.sqrt(MAX_LIGHT_POINTS));
    // Light set k: one jittered point per stratum, a generator of its own per set.
    const lightSet = (k) => lightSamplePoints(scene.light, side, seededRandom(7 + 7919 * k));
    // ?frames=N: light sets a resting view averages (default 32, i.e. 512 light points).
    const frames = Number(new URLSearchParams(window.location.search).get('frames')) || 32;
    // ?bounces=K, ?paths=N, ?restShownFrom=N: the at-rest paths' bounces before the baked light,
    // paths per vertex (0: none; default rest.js restPathsFor) and the passes before they show.
    const query = new URLSearchParams(window.location.search);
    renderer = new Renderer(canvas, data, scene, lightSet, { maxFrames: Math.max(1, Math.min(frames, 1024)),
      bounces: Number(query.get('bounces')) || undefined, restPaths: query.has('paths') ? Number(query.get('paths')) : null,
      restShownFrom: Number(query.get('restShownFrom')) || undefined });
  } catch (e) {
    if (e instanceof WebGLUnavailableError) showFailure('WebGL2 is not available.', e.message);
    else showFailure('The viewer could not start.', String(e.message ?? e));
    return;
  }
  const viewer = new Controller(canvas, data, scene, renderer, isovalues, firstIsovalue(isovalues, embed, view));
  if (viewer.extraction.start(data.volume) && data.fit.note) setNote(data.fit.note);
  viewer.bindControls(embed, view);
  setErrorEstimate(isovalues, data.errorEstimate, viewer.range);
  viewer.gridVersion = running?.job.grid_version ?? null;
  if (running) viewer.follow(running);
  if (embed) {
    embed.listen((c) => { viewer.controls.setIsovalue(c); viewer.setIso(c); });
    embed.report(viewer.iso);
  }
  renderer.setWallIsovalue(viewer.iso, viewer.isovalues);
  renderer.setLevelIsovalue(viewer.iso);
  viewer.requestDraw();
  installProbe(viewer);
}

/** The state of one view and its frame loop: a frame is drawn when something asked for one. */
export class Controller {
  constructor(canvas, data, scene, renderer, isovalues, iso) {
    this.canvas = canvas;
    this.data = data;
    this.scene = scene;
    this.renderer = renderer;
    this.isovalues = isovalues;  // of the grid shown (a running bake's newer grid replaces them)
    this.range = { lo: isovalues[0], hi: isovalues[isovalues.length - 1] };  // the slider's, fixed
    this.camera = new OrbitCamera(renderer.bounds(), scene.up, scene.depth);
    this.base = exposureBase(data);
    renderer.settings.exposure = this.base;
    setBakeWarnings(data.bake?.warnings);
    this.iso = iso;
    this.gridVersion = null;
    this.controls = null;
    this.dirty = true;
    this.rafPending = false;
    this.frameMs = 0;
    this.meanFrameMs = recentMean(16);
    this.frameWaiters = [];     // resolved after the next frame
    this.drawnWaiters = [];     // resolved once one whole light set is shown
    this.convergedWaiters = []; // resolved once the resting view has stopped refining
    this.requestDraw = this.requestDraw.bind(this);
    this.frame = this.frame.bind(this);
    new ResizeObserver(this.requestDraw).observe(canvas);
    this.extraction = new Extraction(renderer, iso, this.requestDraw);
  }

  /** Ask for a frame (one animation frame draws however many asked). */
  requestDraw() {
    this.dirty = true;
    if (!this.rafPending) { this.rafPending = true; requestAnimationFrame(this.frame); }
  }

  /** Resolves once one whole light set is shown. */
  settled = () => new Promise((resolve) => { this.drawnWaiters.push(resolve); this.requestDraw(); });

  /** Resolves once the resting view has averaged all its light sets. */
  converged = () => new Promise((resolve) => { this.convergedWaiters.push(resolve); this.requestDraw(); });

  /** Resolves after the next frame. */
  nextFrame = () => new Promise((resolve) => { this.frameWaiters.push(resolve); this.requestDraw(); });

  /** Show `c`; `moving`: the slider or the sweep set it (a coarse level follows until it rests). */
  setIso(c, moving = false) {
    this.iso = c;
    this.renderer.setWallIsovalue(c, this.isovalues);
    this.requestDraw();
    this.extraction.want(c, moving);
  }

  resize() {
    const { canvas } = this;
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(canvas.clientWidth * dpr));
    const h = Math.max(1, Math.round(canvas.clientHeight * dpr));
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; this.dirty = true; }
  }

  drawNow() {
    this.resize();
    const t0 = performance.now();
    // Shadow points per frame: fewer for big meshes (6 depth faces each), so a frame stays short
    // while sweeping; a resting view catches up over the next frames.
    const triangles = this.extraction.triangles;
    this.renderer.step(this.camera.view(), Math.max(1, Math.min(4, Math.floor(SHADOW_TRIANGLES_PER_FRAME / (6 * (triangles || 1))))),
      { atRest: this.extraction.atRest() });
    this.frameMs = performance.now() - t0;
  }

  frame() {
    const { renderer } = this;
    this.rafPending = false;
    if (!this.dirty) return;
    this.dirty = false;
    this.drawNow();
    setReadout('frame-ms', this.meanFrameMs(this.frameMs).toFixed(1));
    setReadout('shadow-samples', String(renderer.samplesShown()));
    setReadout('rest-paths', renderer.rest?.readout() ?? '–');
    if (renderer.refining() || (this.extraction.atRest() && renderer.restWorking())) this.requestDraw();
    while (this.frameWaiters.length) this.frameWaiters.shift()();
    if (this.extraction.meshIso !== null) {
      document.body.dataset.ready = '1';
      if (renderer.complete()) {
        while (this.drawnWaiters.length) this.drawnWaiters.shift()();
      }
      if (!renderer.refining()) {
        while (this.convergedWaiters.length) this.convergedWaiters.shift()();
      }
    }
  }

  /** The panel's controls, the pointer's orbit, the Record button, and a published folder's first view. */
  bindControls(embed, view) {
    const { canvas, camera, renderer } = this;
    const requestDraw = this.requestDraw;
    this.controls = bindControls({ ...this.range, value: this.iso }, {
      isovalue: (c) => { this.setIso(c, true); embed?.report(c); },  // the slider or the sweep moved it
      mode: (m) => { renderer.settings.mode = m; renderer.setWallIsovalue(this.iso, this.isovalues); requestDraw(); },
      specular: (b) => { renderer.settings.specular = b; requestDraw(); },
      walls: (b) => { renderer.settings.walls = b; requestDraw(); },
      exposure: (ev) => { renderer.settings.exposure = this.base * 2 ** ev; requestDraw(); },
      resetView: () => { camera.reset(); requestDraw(); },
      screenshot: () => {
        renderer.present(); // the drawing buffer is only valid until the task ends: capture right after drawing
        saveScreenshot(canvas, { isovalue: this.iso, mode: renderer.settings.mode, job: jobIdFromLocation() });
      },
    });
    bindOrbit(canvas, camera, requestDraw);
    bindRecord(canvas, document.getElementById('record'), () => `illumgrid-${jobIdFromLocation() ?? 'view'}-${renderer.settings.mode}.webm`);
    if (view?.mode) { this.controls.setMode(view.mode); renderer.settings.mode = view.mode; }
    if (view?.camera) {
      const { azimuth_deg: az = 0, elevation_deg: el, zoom = 1 } = view.camera;
      camera.orbit((az * Math.PI) / 180, el == null ? 0 : (el * Math.PI) / 180 - camera.elevation);
      camera.zoom(1 / zoom);
    }
  }

  /** Follow a running bake (`running`: {id, job}): its progress under the slider, and each newer grid's lighting once it lands. */
  async follow(running) {
    const { renderer } = this;
    for (;;) {
      await new Promise((res) => setTimeout(res, 1000));
      let seen;
      try { seen = await fetchJob(running.id); } catch { continue; }
      if (seen.state === 'failed' || seen.state === 'cancelled') { setBakeProgress(`The bake ${seen.state}; showing its last partial grid.`); return; }
      if (seen.state !== 'done') {
        setBakeProgress(`Still baking, showing partial grid ${this.gridVersion} of ${seen.grid_versions}: ${describeJob(seen).detail}`);
      }
      if (seen.grid_version > this.gridVersion) {
        let next;
        try { next = await loadGridFile(running.id); } catch { continue; }
        this.gridVersion = seen.grid_version;
        this.isovalues = next.isovalues;
        renderer.setLighting(next);
        renderer.setLevelIsovalue(this.extraction.meshIso ?? this.iso);
        renderer.setWallIsovalue(this.iso, this.isovalues);
        setErrorEstimate(this.isovalues, next.errorEstimate, this.range);
        this.requestDraw();
      }
      if (seen.state === 'done' && this.gridVersion >= seen.grid_version) { setBakeProgress(null); return; }
    }
  }
}
