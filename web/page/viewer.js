// Entry point of /view/{id}: wait for the job, load it, extract surfaces in the worker, draw.

import { JobError, describeJob, fetchJob, jobIdFromLocation, loadGridFile, loadJobData, loadPublished, manifestUrl, waitForJob } from './loader.js';
import { readScene, lightSamplePoints, seededRandom } from '../light/scene.js';
import { Renderer, OrbitCamera, WebGLUnavailableError, MAX_LIGHT_POINTS } from '../draw/render.js';
import { bindControls, bindOrbit, hideStatus, setBakeProgress, setBakeWarnings, setErrorEstimate, setNote, setReadout, setTitle, showStatus } from './ui.js';
import { volumeNormals } from '../mc/volume.js';
import { transformPoint } from '../draw/math.js';
import { MeshPool, MAX_WORKERS, meshBuffers } from '../mc/pool.js';
import { readFrame } from '../draw/frame.js';
import { embedding } from './embed.js';
import { saveScreenshot } from './screenshot.js';
import { bindRecord } from './record.js';
import { CoarseLevel, REST_MS, fitToGpu, textureLimits } from '../mc/detail.js';

const canvas = document.getElementById('view');
const SHADOW_TRIANGLES_PER_FRAME = 4e6;  // triangles drawn into shadow maps per frame, at most

function fail(text, detail = '') {
  showStatus(text, { error: true, detail });
  document.body.dataset.state = 'error';
}

async function main() {
  const embed = embedding();  // in the notebook widget's frame: the data comes from the host page
  const published = embed ? null : manifestUrl();  // a published folder's page (service/publish.py)
  const id = embed || published ? null : jobIdFromLocation();
  if (!id && !embed && !published) { fail('No job given.', 'Open /view/{job id} or add ?job={id}.'); return; }
  const probe = document.createElement('canvas').getContext('webgl2');
  if (!probe) {
    fail('WebGL2 is not available in this browser.', 'The viewer draws with WebGL2; try a current Chrome, Firefox or Safari.');
    return;
  }
  const limits = textureLimits(probe);
  probe.getExtension('WEBGL_lose_context')?.loseContext();
  // The finest level of the volume that fits this GPU (detail.js), with a note where it is coarser.
  const fitted = async (d) => {
    showStatus('Fitting the volume to this GPU…', { fraction: null });
    const fit = await fitToGpu(d.volume, limits);
    return { ...d, volume: fit.volume, fit: { factor: fit.factor, note: fit.note, dims: d.volume.dims } };
  };

  let data;
  let job = null;
  try {
    if (embed) {
      showStatus('Receiving the volume and illumination grid…', { fraction: null });
      data = await embed.receive();
      start(await fitted(data), embed);
      return;
    }
    if (published) {
      document.body.dataset.state = 'loading';
      const { manifest, data: loaded } = await loadPublished(published,
        (fraction, detail) => showStatus('Loading volume and illumination grid…', { fraction, detail }));
      setTitle(manifest.title, manifest.caption);
      start(await fitted(loaded), null, null, manifest.view);
      return;
    }
    // A running job's first partial grid (coarse in value) is enough to start; newer ones follow.
    job = await waitForJob(id, (seen) => {
      if (seen.state === 'queued' || seen.state === 'running') {
        const { fraction, detail } = describeJob(seen);
        document.body.dataset.state = seen.state;
        showStatus(seen.state === 'queued' ? 'The job is queued; waiting for it to start…' : 'The job is still running: baking the illumination grid…',
          { fraction, detail });
      }
    }, 1000, (seen) => seen.grid_version > 0);
    document.body.dataset.state = 'loading';
    showStatus('Loading volume and illumination grid…', { fraction: 0 });
    // ?volume=f32|u16|u8|auto: the download's encoding (service/encodings.py; default auto).
    data = await loadJobData(id, (fraction, detail) => showStatus('Loading volume and illumination grid…', { fraction, detail }),
      new URLSearchParams(location.search).get('volume') ?? 'auto');
    data = await fitted(data);
  } catch (e) {
    if (e instanceof JobError && e.kind === 'unknown') fail('Unknown job.', e.message);
    else if (e instanceof JobError && e.kind === 'failed') fail('The job failed.', e.message);
    else if (e instanceof JobError && e.kind === 'cancelled') fail('The job was cancelled.', '');
    else fail('Could not load the job.', String(e.message ?? e));
    return;
  }
  start(data, null, job.state === 'done' ? null : { id, job });
}

/**
 * A function that takes a time in ms and returns the mean of the last `n` it took: browsers whose
 * performance.now() steps by 1 ms (Firefox) time a short frame as 0 or 1, their mean as it is.
 */
function recentMean(n) {
  const last = [];
  return (ms) => {
    last.push(ms);
    if (last.length > n) last.shift();
    return last.reduce((a, b) => a + b, 0) / last.length;
  };
}

function exposureBase(data) {
  // Put the walls' (or grid's) mean luminance near the middle of the tone curve.
  const src = data.walls?.total ?? null;
  let sum = 0;
  let n = 0;
  if (src && src.length) {
    for (let i = 0; i < src.length; i += 3) { sum += 0.2126 * src[i] + 0.7152 * src[i + 1] + 0.0722 * src[i + 2]; n++; }
  }
  const mean = n ? sum / n : 0;
  return mean > 0 ? 0.6 / mean : 1;
}

/**
 * Draw `data` (loader.js decodeJobData); `embed`: the frame's messages (embed.js) or null;
 * `running`: {id, job} of a job still baking, whose newer grids replace the lighting as they come;
 * `view`: the first view of a published folder (service/publish.py `PublishedView`) or null.
 */
function start(data, embed = null, running = null, view = null) {
  let isovalues = data.isovalues.length ? data.isovalues : Float32Array.of(0.5);
  const range = { lo: isovalues[0], hi: isovalues[isovalues.length - 1] };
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
    if (e instanceof WebGLUnavailableError) fail('WebGL2 is not available.', e.message);
    else fail('The viewer could not start.', String(e.message ?? e));
    return;
  }
  const camera = new OrbitCamera(renderer.bounds(), scene.up, scene.depth);
  const base = exposureBase(data);
  renderer.settings.exposure = base;
  setBakeWarnings(data.bake?.warnings);

  let iso = isovalues[Math.floor((isovalues.length - 1) / 2)] ?? range.lo;
  if (isovalues.length > 1) iso = 0.5 * (isovalues[Math.floor((isovalues.length - 1) / 2)] + isovalues[Math.ceil((isovalues.length - 1) / 2)]);
  if (embed?.isovalue != null) iso = embed.isovalue;
  if (view?.isovalue != null) iso = view.isovalue;
  let meshIso = null;
  let triangles = 0;
  let dirty = true;
  let rafPending = false;
  let frameMs = 0;
  const meanFrameMs = recentMean(16);
  const meanExtractMs = recentMean(8);
  const frameWaiters = [];     // resolved after the next frame
  const drawnWaiters = [];     // resolved once one whole light set is shown
  const convergedWaiters = []; // resolved once the resting view has stopped refining

  const resize = () => {
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(canvas.clientWidth * dpr));
    const h = Math.max(1, Math.round(canvas.clientHeight * dpr));
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; dirty = true; }
  };

  const drawNow = () => {
    resize();
    const t0 = performance.now();
    // Shadow points per frame: fewer for big meshes (6 depth faces each), so a frame stays short
    // while sweeping; a resting view catches up over the next frames.
    renderer.step(camera.view(), Math.max(1, Math.min(4, Math.floor(SHADOW_TRIANGLES_PER_FRAME / (6 * (triangles || 1))))),
      { atRest: atRest() });
    frameMs = performance.now() - t0;
  };

  const frame = () => {
    rafPending = false;
    if (!dirty) return;
    dirty = false;
    drawNow();
    setReadout('frame-ms', meanFrameMs(frameMs).toFixed(1));
    setReadout('shadow-samples', String(renderer.samplesShown()));
    setReadout('rest-paths', renderer.rest?.readout() ?? '–');
    if (renderer.refining() || (atRest() && renderer.restWorking())) requestDraw();
    while (frameWaiters.length) frameWaiters.shift()();
    if (meshIso !== null) {
      document.body.dataset.ready = '1';
      if (renderer.complete()) {
        while (drawnWaiters.length) drawnWaiters.shift()();
      }
      if (!renderer.refining()) {
        while (convergedWaiters.length) convergedWaiters.shift()();
      }
    }
  };
  function requestDraw() {
    dirty = true;
    if (!rafPending) { rafPending = true; requestAnimationFrame(frame); }
  }
  new ResizeObserver(requestDraw).observe(canvas);

  // Surface extraction in the worker: one request in flight, the latest isovalue wins.
  let worker = null;
  let inFlight = false;
  let wanted = iso;
  let nextId = 1;
  const isoWaiters = [];
  const timing = { extractMs: null, uploadMs: null, roundTripMs: null, coarseMs: null };
  // On a GPU, where the volume fits a texture, the GPU makes the surface: the workers find only
  // the cut cells and the GPU makes their triangles ('cells': a round trip about 5x shorter than
  // positions and normals from one worker, docs/viewer.md). A renderer that rasterises on the
  // CPU (SwiftShader, llvmpipe) would do that work on the CPU again, far slower (seconds), so
  // there the workers make positions and normals ('cpu'). ?vertices=cells|cpu overrides.
  const askedVertices = new URLSearchParams(location.search).get('vertices');
  let vertices = !renderer.gpuVertices ? 'cpu'
    : ['cells', 'cpu'].includes(askedVertices) ? askedVertices : renderer.softwareGpu ? 'cpu' : 'cells';
  let sentAt = 0;
  // While the slider moves, a coarse level (detail.js) is extracted, and the full one once it has
  // rested REST_MS; meshLevel says which is shown.
  let meshLevel = null;
  let fullIso = null;
  let sliding = false;
  const atRest = () => meshLevel === 'full' && !sliding && meshIso === wanted;  // input always wins
  let restTimer = 0;
  const showCoarse = (m) => {
    timing.coarseMs = m.ms;
    if (meshLevel === 'full' && meshIso === wanted) return;  // the full level is already there
    renderer.setLevelIsovalue(m.iso);
    renderer.setSurfaceParts([m], m.iso);
    meshIso = m.iso;
    meshLevel = 'coarse';
    triangles = m.triangleCount;
    setReadout('triangles', String(triangles));
    requestDraw();
  };
  let coarse = null;
  const extract = () => {
    if (!worker || inFlight || wanted === fullIso || (sliding && coarse)) return;
    inFlight = true;
    sentAt = performance.now();
    worker.postMessage({ type: 'extract', iso: wanted, id: nextId++, cells: vertices === 'cells' });
  };
  /** `moving`: the slider or the sweep set it (the coarse level then follows until it rests). */
  const setIso = (c, moving = false) => {
    iso = c;
    wanted = c;
    renderer.setWallIsovalue(c, isovalues);
    requestDraw();
    if (moving && coarse) {
      sliding = true;
      clearTimeout(restTimer);
      restTimer = setTimeout(() => { sliding = false; extract(); }, REST_MS);
      coarse.request(c);
    }
    extract();
  };
  try {
    // Slabs over several workers pay off from 2 cores (measured on 2: a pool of 2 wasm workers
    // sweeps the head at 128^3 and 256^3 1.3-1.5x faster than one); ?workers=N overrides.
    const asked = Number(new URLSearchParams(location.search).get('workers'));
    const cores = navigator.hardwareConcurrency || 1;
    const count = asked > 0 ? asked : (cores >= 2 ? Math.min(Math.max(2, cores - 1), MAX_WORKERS) : 1);
    worker = count > 1
      ? new MeshPool(new URL('../mc/worker.js', import.meta.url), { workers: count })
      : new Worker(new URL('../mc/worker.js', import.meta.url), { type: 'module' });
  } catch (e) {
    worker = null;
  }
  if (worker) {
    worker.onerror = (e) => {
      e.preventDefault?.();
      worker = null;
      setNote('Surface extraction is unavailable (the marching-cubes worker did not load); showing the box only.');
      hideStatus();
      requestDraw();
    };
    worker.onmessage = (e) => {
      const m = e.data;
      if (m.type === 'ready') {
        hideStatus();
        extract();
      } else if (m.type === 'mesh') {
        inFlight = false;
        const t0 = performance.now();
        const parts = m.parts ?? [m];
        if (meshLevel === 'coarse' && m.iso !== wanted) {  // the slider moved on: keep the coarse one
          worker.postMessage({ type: 'recycle', parts }, meshBuffers(parts));
          extract();
          return;
        }
        renderer.setLevelIsovalue(m.iso);  // the indirect light of the surface drawn, not the slider's
        try {
          renderer.setSurfaceParts(parts, m.iso);
        } catch (error) {
          if (vertices === 'cpu' || !(error instanceof RangeError)) throw error;
          // More cut cells than this GPU's textures hold: the workers make the vertices from now on.
          console.warn(`${error.message}: surface vertices are made on the CPU from now on`);
          vertices = 'cpu';
          extract();
          return;
        }
        Object.assign(timing, { extractMs: m.ms, uploadMs: performance.now() - t0, roundTripMs: t0 - sentAt });
        // The GPU holds the mesh now: its buffers go back for the next extraction to write into.
        worker.postMessage({ type: 'recycle', parts }, meshBuffers(parts));
        meshIso = m.iso;
        fullIso = m.iso;
        meshLevel = 'full';
        triangles = m.triangleCount;
        setReadout('extract-ms', meanExtractMs(Number(m.ms)).toFixed(1));
        setReadout('triangles', String(triangles));
        requestDraw();
        for (let i = isoWaiters.length - 1; i >= 0; i--) {
          if (isoWaiters[i].iso === m.iso) { isoWaiters[i].resolve(); isoWaiters.splice(i, 1); }
        }
        extract();
      } else if (m.type === 'error') {
        inFlight = false;
        setNote(`Surface extraction failed: ${m.message ?? 'unknown error'}`);
      }
    };
    const v = data.volume;
    showStatus('Indexing the volume for surface extraction…', { fraction: null });
    worker.postMessage({ type: 'volume', data: v.data.slice(), dims: v.dims, spacing: v.spacing, origin: v.origin, scale: v.scale, offset: v.offset });
    if (data.fit.note) setNote(data.fit.note);
    coarse = CoarseLevel.create(v, showCoarse);
  }

  const controls = bindControls({ ...range, value: iso }, {
    isovalue: (c) => { setIso(c, true); embed?.report(c); },  // the slider or the sweep moved it
    mode: (m) => { renderer.settings.mode = m; renderer.setWallIsovalue(iso, isovalues); requestDraw(); },
    specular: (b) => { renderer.settings.specular = b; requestDraw(); },
    walls: (b) => { renderer.settings.walls = b; requestDraw(); },
    exposure: (ev) => { renderer.settings.exposure = base * 2 ** ev; requestDraw(); },
    resetView: () => { camera.reset(); requestDraw(); },
    screenshot: () => {
      renderer.present(); // the drawing buffer is only valid until the task ends: capture right after drawing
      saveScreenshot(canvas, { isovalue: iso, mode: renderer.settings.mode, job: jobIdFromLocation() });
    },
  });
  bindOrbit(canvas, camera, requestDraw);
  bindRecord(canvas, document.getElementById('record'), () => `illumgrid-${jobIdFromLocation() ?? 'view'}-${renderer.settings.mode}.webm`);
  if (view?.mode) { controls.setMode(view.mode); renderer.settings.mode = view.mode; }
  if (view?.camera) {
    const { azimuth_deg: az = 0, elevation_deg: el, zoom = 1 } = view.camera;
    camera.orbit((az * Math.PI) / 180, el == null ? 0 : (el * Math.PI) / 180 - camera.elevation);
    camera.zoom(1 / zoom);
  }
  setErrorEstimate(isovalues, data.errorEstimate, range);
  let gridVersion = running?.job.grid_version ?? null;
  if (running) {
    // Follow the bake: its progress under the slider, and each newer grid's lighting once it lands.
    const follow = async () => {
      for (;;) {
        await new Promise((res) => setTimeout(res, 1000));
        let seen;
        try { seen = await fetchJob(running.id); } catch { continue; }
        if (seen.state === 'failed' || seen.state === 'cancelled') { setBakeProgress(`The bake ${seen.state}; showing its last partial grid.`); return; }
        if (seen.state !== 'done') {
          setBakeProgress(`Still baking, showing partial grid ${gridVersion} of ${seen.grid_versions}: ${describeJob(seen).detail}`);
        }
        if (seen.grid_version > gridVersion) {
          let next;
          try { next = await loadGridFile(running.id); } catch { continue; }
          gridVersion = seen.grid_version;
          isovalues = next.isovalues;
          renderer.setLighting(next);
          renderer.setLevelIsovalue(meshIso ?? iso);
          renderer.setWallIsovalue(iso, isovalues);
          setErrorEstimate(isovalues, next.errorEstimate, range);
          requestDraw();
        }
        if (seen.state === 'done' && gridVersion >= seen.grid_version) { setBakeProgress(null); return; }
      }
    };
    follow();
  }
  if (embed) {
    embed.listen((c) => { controls.setIsovalue(c); setIso(c); });
    embed.report(iso);
  }
  renderer.setWallIsovalue(iso, isovalues);
  renderer.setLevelIsovalue(iso);
  requestDraw();

  const settled = () => new Promise((resolve) => { drawnWaiters.push(resolve); requestDraw(); });
  const converged = () => new Promise((resolve) => { convergedWaiters.push(resolve); requestDraw(); });
  const nextFrame = () => new Promise((resolve) => { frameWaiters.push(resolve); requestDraw(); });

  // A small hook for tests and scripts.
  window.illumgrid = {
    get isovalues() { return Array.from(isovalues); },
    /**
     * Set the isovalue; resolves once its surface is drawn with one whole light set, or with
     * `until: 'drawn'` after the first frame that shows it (as while sweeping).
     */
    setIsovalue(c, { until = 'settled' } = {}) {
      controls.setIsovalue(c);
      const done = new Promise((resolve) => {
        if (fullIso === c) resolve(); else isoWaiters.push({ iso: c, resolve });
      });
      setIso(c);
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
      requestDraw();
      return ms;
    },
    setMode(m) {
      if (!['grid', 'hybrid', 'local'].includes(m)) throw new RangeError(`mode ${m} is not grid, hybrid or local`);
      controls.setMode(m);
      renderer.settings.mode = m;
      renderer.setWallIsovalue(iso, isovalues);
      return settled();
    },
    setOptions({ specular, walls, exposureEv } = {}) {
      controls.setOptions({ specular, walls, exposureEv });
      if (specular !== undefined) renderer.settings.specular = specular;
      if (walls !== undefined) renderer.settings.walls = walls;
      if (exposureEv !== undefined) renderer.settings.exposure = base * 2 ** exposureEv;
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
      requestDraw();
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
      return {
        isovalue: iso, meshIsovalue: meshIso, triangles, mode: renderer.settings.mode,
        pointsReady: renderer.pointsReady, lightPoints: renderer.lightPoints.length,
        framesAveraged: renderer.frames, samplesShown: renderer.samplesShown(), refining: renderer.refining(),
        canvas: [canvas.width, canvas.height], ...timing,
        light: scene.light, material: scene.material, bounds: renderer.bounds(), frameMs,
        levels: renderer.levelState(), vertices, gpu: renderer.gpuName, softwareGpu: renderer.softwareGpu,
        rest: renderer.rest?.state() ?? null,
        meshLevel, coarseFactor: coarse?.factor ?? 1, gridVersion,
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

main().catch((e) => fail('The viewer stopped on an error.', String(e?.message ?? e)));
