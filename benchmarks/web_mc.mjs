// Time marching cubes per isovalue on the volumes users sweep: the `head` demo and a heavy synthetic
// field; both engines, web/mc/mc.js (plain JavaScript) and web/mc/wasm.js (WebAssembly), in one run.
//
// usage: node benchmarks/web_mc.mjs [sizes=64,128,256] [repeats=15] [engines=js,js-c,wasm,wasm-c]
//        node benchmarks/web_mc.mjs --chromium [sizes=64,128,256] [repeats=10] [targets=wasm,pool2,pool2c] [sweep=16] [sweeps=3]
//
// head: worker.demos.make_demo('head', size=N), written to raw float32 once by a small Python
// step (the project's .venv) and cached under the system's temp folder; isovalues 50, 130, 170
// (T1-like intensities 0..265: scalp and cortex, skull, white matter). heavy: a ball whose shell
// is folded by a gyroid and roughened by random waves; isovalues 0.15, 0.3, 0.45. A size 'ct'
// (node mode) is the CT demo, make_demo('ct'): 512 x 512 x 600 whole Hounsfield units, isovalues
// -500, 200, 700 (skin, soft tissue to bone, bone; 40, soft tissue itself, lies in its noise);
// heavy is left out at sizes over 256 (its generator is slow).
//
// Node mode prints, per volume, size, isovalue and engine (js, wasm, and 'js-c', 'wasm-c': the cut
// cells only, extractCells, whose triangles the GPU makes; their vertices column is the cut cells): triangles, vertices, the best CPU ms of
// `repeats` extractions (this thread's CPU time: steadier than wall time on a shared machine), the
// median wall ms, and the index build (best CPU ms of 3); the engines take turns extraction by
// extraction (so a busy spell of the machine hits them all), and first/this is the ratio of the first
// engine's best CPU ms to each other engine's (and of their index builds). Engines ending in 16
// ('js16', 'wasm16', with -c for cut cells) take the volume in 16 bits as the page keeps it
// (worker/formats/encodings.py's rule: exact where the samples are whole numbers, else quantised), each
// wasm sample type in a module instance of its own, so turns do not copy volumes.
// Chromium mode (headless, playwright from the .venv) times a page's round trip per isovalue as the
// viewer does it, from posting {type: 'extract'} to the mesh uploaded into GPU buffers (gpu-mesh.js's
// GpuMesh) and handed back, for each target on the same volume in one page, the targets taking
// turns round by round: 'wasm' (one mc/worker.js, wasm engine), 'js' (the same worker kept to
// mc.js: its wasm import blocked by the server), 'poolN' (MeshPool of N), 'poolNb' (MeshPool of N
// with slabs re-cut per isovalue to split its active bricks evenly, outside the timings: what
// such balancing could gain at best), and any of these with a trailing 'c' (e.g. 'pool2c', the
// viewer's default on a GPU): cut cells only, their
// triangles made on the GPU (CellTriangles) after the round trip, which ends once the cells are
// uploaded and the drawing issued; 'make' is then the wait for those triangles (a one-float
// readback), here made by SwiftShader on these same two CPU cores, not by a GPU. Prints best and median wall ms, the upload's and each slab's
// own ms, a sweep's ms per isovalue, the first extraction of the volume, the first target's round
// trip over each one's, and the load average (other work on a 2-core machine shows in the figures).
import { execFileSync } from 'node:child_process';
import { existsSync, mkdirSync, readFileSync, readdirSync, writeFileSync } from 'node:fs';
import { createServer } from 'node:http';
import { loadavg, tmpdir } from 'node:os';
import { dirname, join } from 'node:path';
import { fileURLToPath, pathToFileURL } from 'node:url';
import * as js from '../web/mc/mc.js';
import * as wasm from '../web/mc/wasm.js';
import { seededRandom } from '../web/light/scene.js';

const REPO = join(dirname(fileURLToPath(import.meta.url)), '..');
const CACHE = join(tmpdir(), 'illumgrid-web-mc');
const HEAD_ISOVALUES = [50, 130, 170];
const HEAVY_ISOVALUES = [0.15, 0.3, 0.45];

export function headLikeVolume(n, seed = 1) {
  const random = seededRandom(seed);
  const waves = Array.from({ length: 6 }, () => ({
    k: [0, 1, 2].map(() => (random() - 0.5) * 0.5),
    phase: random() * 2 * Math.PI,
    amp: 0.04 + 0.04 * random(),
  }));
  const volume = new Float32Array(n * n * n);
  const fold = (2 * Math.PI * 6) / n; // six gyroid periods across the box
  let v = 0;
  for (let k = 0; k < n; k++) {
    for (let j = 0; j < n; j++) {
      for (let i = 0; i < n; i++, v++) {
        const x = (2 * i) / (n - 1) - 1;
        const y = (2 * j) / (n - 1) - 1;
        const z = (2 * k) / (n - 1) - 1;
        const r = Math.sqrt(x * x + 1.2 * y * y + 0.9 * z * z);
        const gyroid = Math.sin(i * fold) * Math.cos(j * fold) + Math.sin(j * fold) * Math.cos(k * fold) +
          Math.sin(k * fold) * Math.cos(i * fold);
        let noise = 0;
        for (const w of waves) noise += w.amp * Math.sin(w.k[0] * i * 8 / n * 16 + w.k[1] * j * 8 / n * 16 + w.k[2] * k * 8 / n * 16 + w.phase);
        volume[v] = Math.max(0, 1 - r) * (1 + 0.25 * gyroid) + noise;
      }
    }
  }
  return volume;
}

/** A demo (head at n^3, or the CT at its own size) as a raw float32 file (written by Python once) and its frame. */
function demoFile(name, n) {
  const path = join(CACHE, `${name}_${n}.f32`);
  const metaPath = join(CACHE, `${name}_${n}.json`);
  if (!existsSync(path) || !existsSync(metaPath)) {
    mkdirSync(CACHE, { recursive: true });
    const python = join(REPO, '.venv', 'bin', 'python');
    execFileSync(python, ['-c', `
import json, sys
from illumgrid.worker.demos import make_demo
v = make_demo('${name}', size=${n === 'ct' ? 'None' : n})
v.values.astype('<f4').tofile(sys.argv[1])
json.dump({'dims': list(v.shape_xyz), 'spacing': list(v.spacing), 'origin': list(v.origin)}, open(sys.argv[2], 'w'))
`, path, metaPath], { cwd: REPO, stdio: ['ignore', 'inherit', 'inherit'] });
  }
  return { path, ...JSON.parse(readFileSync(metaPath, 'utf8')) };
}

function ctVolume() {
  const file = demoFile('ct', 'ct');
  const bytes = readFileSync(file.path);
  const data = new Float32Array(bytes.buffer.slice(bytes.byteOffset, bytes.byteOffset + bytes.byteLength));
  return { name: 'ct', data, dims: file.dims, spacing: file.spacing, origin: file.origin, isovalues: [-500, 200, 700] };
}

/**
 * `data` in 16 bits as worker/formats/encodings.py sends it: {data: Uint16Array, scale, offset} with
 * value = offset + scale * sample, exact where every sample is a whole number within 65535 steps.
 */
function asUint16(data) {
  let lo = Infinity;
  let hi = -Infinity;
  let whole = true;
  for (let v = 0; v < data.length; v++) {
    lo = Math.min(lo, data[v]);
    hi = Math.max(hi, data[v]);
    whole = whole && Number.isInteger(data[v]);
  }
  const scale = whole && hi - lo <= 65535 ? 1 : (hi - lo) / 65535 || 1;
  const out = new Uint16Array(data.length); // (TypedArray.from with a map collects a list first)
  for (let v = 0; v < data.length; v++) out[v] = Math.round((data[v] - lo) / scale);
  return { data: out, scale, offset: lo };
}

function headVolume(n) {
  const file = demoFile('head', n);
  const bytes = readFileSync(file.path);
  const data = new Float32Array(bytes.buffer.slice(bytes.byteOffset, bytes.byteOffset + bytes.byteLength));
  return { name: 'head', data, dims: file.dims, spacing: file.spacing, origin: file.origin, isovalues: HEAD_ISOVALUES };
}

function heavyVolume(n) {
  return { name: 'heavy', data: headLikeVolume(n), dims: [n, n, n], spacing: [1, 1, 1], origin: [0, 0, 0], isovalues: HEAVY_ISOVALUES };
}

function median(xs) {
  const s = [...xs].sort((a, b) => a - b);
  return s[Math.floor(s.length / 2)];
}

function cpuMs(f) {
  const c0 = process.cpuUsage();
  f();
  const c = process.cpuUsage(c0);
  return (c.user + c.system) / 1000;
}

async function timeNode(sizes, repeats, names) {
  const wasm16 = await import('../web/mc/wasm.js?16'); // a second instance: its own linear memory
  const modules = { js, 'js-c': js, wasm, 'wasm-c': wasm, js16: js, 'js16-c': js, wasm16, 'wasm16-c': wasm16 };
  const engines = names.map((name) => {
    if (!modules[name]) throw new Error(`unknown engine ${name}; known: ${Object.keys(modules).join(', ')}`);
    return [name, modules[name]];
  });
  const [first] = names;
  console.log(`volume size   iso  engine    triangles  vertices  cpu_ms  wall_ms  index_ms  ${first}/this  index ${first}/this`);
  const volumes = [];
  for (const make of [headVolume, heavyVolume]) {
    for (const n of sizes) if (n !== 'ct' && (make === headVolume || n <= 256)) volumes.push([make, n]);
  }
  if (sizes.includes('ct')) volumes.push([ctVolume, 'ct']);
  for (const [make, n] of volumes) {
    {
      const vol = make(n);
      const small = names.some((name) => name.includes('16')) ? asUint16(vol.data) : null;
      const samples = (name) => (name.includes('16') ? small.data : vol.data);
      const toSamples = (name, iso) => (name.includes('16') ? (iso - small.offset) / small.scale : iso);
      const index = {};
      const builds = Object.fromEntries(engines.map(([name]) => [name, []]));
      for (let r = 0; r < 3; r++) {
        for (const [name, e] of engines) builds[name].push(cpuMs(() => { index[name] = e.buildIndex(samples(name), vol.dims); }));
      }
      const mesh = {};
      const run = (name, e, iso) => {
        const data = samples(name);
        const at = toSamples(name, iso);
        mesh[name] = name.endsWith('-c') ? e.extractCells(data, vol.dims, at, index[name], mesh[name])
          : e.extract(data, vol.dims, vol.spacing, vol.origin, at, index[name], mesh[name]);
      };
      for (const iso of vol.isovalues) for (const [name, e] of engines) run(name, e, iso); // warm up
      for (const iso of vol.isovalues) {
        const cpu = Object.fromEntries(engines.map(([name]) => [name, []]));
        const wall = Object.fromEntries(engines.map(([name]) => [name, []]));
        for (let r = 0; r < repeats; r++) {
          for (const [name, e] of engines) {
            const t0 = performance.now();
            cpu[name].push(cpuMs(() => run(name, e, iso)));
            wall[name].push(performance.now() - t0);
          }
        }
        // Engines on the same samples make the same mesh (16 bits of a float volume are quantised).
        const same = (a, b) => mesh[a].triangleCount === mesh[b].triangleCount;
        for (const [name] of engines) {
          const twin = engines.find(([other]) => other.includes('16') === name.includes('16'))[0];
          if (!same(name, twin)) throw new Error(`${vol.name} ${n} iso ${iso}: ${name} and ${twin} differ in size`);
        }
        for (const [name] of engines) {
          const ratio = name !== first ? (Math.min(...cpu[first]) / Math.min(...cpu[name])).toFixed(2) : '';
          const indexRatio = name !== first ? (Math.min(...builds[first]) / Math.min(...builds[name])).toFixed(2) : '';
          console.log(`${vol.name.padEnd(6)} ${String(n).padStart(4)}  ${String(iso).padStart(4)}  ${name.padEnd(8)}  ` +
            `${String(mesh[name].triangleCount).padStart(9)}  ${String(mesh[name].vertexCount ?? mesh[name].cellCount).padStart(8)}  ` +
            `${Math.min(...cpu[name]).toFixed(2).padStart(6)}  ${median(wall[name]).toFixed(2).padStart(7)}  ` +
            `${Math.min(...builds[name]).toFixed(1).padStart(8)}  ${ratio.padStart(first.length + 5)}  ` +
            `${indexRatio.padStart(first.length + 11)}`);
        }
      }
    }
  }
}

/** playwright's own JavaScript package, shipped inside the Python package in the .venv. */
async function importPlaywright() {
  const lib = join(REPO, '.venv', 'lib');
  for (const python of readdirSync(lib)) {
    const entry = join(lib, python, 'site-packages', 'playwright', 'driver', 'package', 'index.mjs');
    if (existsSync(entry)) return import(pathToFileURL(entry).href);
  }
  throw new Error(`playwright's driver package not found under ${lib}`);
}

/** Serve web/ at /web/ and raw volumes at /vol/<name>. */
function serve(volumes) {
  const server = createServer((req, res) => {
    const url = new URL(req.url, 'http://x');
    if (url.pathname.startsWith('/vol/')) {
      const body = volumes.get(url.pathname.slice(5));
      if (!body) { res.writeHead(404).end(); return; }
      res.writeHead(200, { 'content-type': 'application/octet-stream' }).end(Buffer.from(body.buffer, body.byteOffset, body.byteLength));
      return;
    }
    // /nowasm/web/... serves web/ without its .wasm files: the worker there falls back to mc.js.
    const noWasm = url.pathname.startsWith('/nowasm/');
    const route = noWasm ? url.pathname.slice('/nowasm'.length) : url.pathname;
    const path = join(REPO, 'web', route.replace(/^\/web\//, '').replace(/\.\./g, ''));
    if (!route.startsWith('/web/') || !existsSync(path) || (noWasm && path.endsWith('.wasm'))) { res.writeHead(404).end(); return; }
    const type = path.endsWith('.js') ? 'text/javascript' : path.endsWith('.wasm') ? 'application/wasm' : 'text/plain';
    res.writeHead(200, { 'content-type': type }).end(readFileSync(path));
  });
  return new Promise((resolve) => server.listen(0, '127.0.0.1', () => resolve(server)));
}

/**
 * In the page: the targets (one worker or a MeshPool each) on the same volume, timed in turns,
 * round by round, so a busy spell of the machine hits them all. Targets: 'wasm' (one
 * mc/worker.js, wasm engine), 'js' (one worker kept to mc.js), 'poolN' (MeshPool of N wasm
 * workers, z slabs of equal extent), 'poolNb' (MeshPool of N whose slabs split the active bricks
 * of each isovalue evenly: the volume re-sent per isovalue, outside the timings, to measure what
 * such balancing could gain at best).
 */
const PAGE_TIMING = async ([volumeUrl, dims, spacing, origin, isovalues, repeats, targets, sweep, sweeps]) => {
  const volume = new Float32Array(await (await fetch(volumeUrl)).arrayBuffer());
  const { MeshPool, meshBuffers } = await import('/web/mc/pool.js');
  const { CellTriangles, GpuMesh, volumeTexture } = await import('/web/draw/render.js');
  const { buildIndex } = await import('/web/mc/mc.js');
  const gl = document.createElement('canvas').getContext('webgl2');
  const BRICK = 4;
  const needsCells = targets.some((name) => name.endsWith('c'));
  const cellTriangles = needsCells ? new CellTriangles(gl, { dims, spacing, origin }, volumeTexture(gl, { data: volume, dims })) : null;
  const probe = new Float32Array(1);
  const index = buildIndex(volume, dims);
  /** Cell-layer cuts (multiples of BRICK) giving each of `n` slabs as many of iso's active bricks. */
  const balancedSlabs = (iso, n) => {
    const [nbx, nby, nbz] = index.bricks;
    const per = new Float64Array(nbz);
    for (let b = 0; b < nbx * nby * nbz; b++) if (index.min[b] <= iso && index.max[b] > iso) per[Math.floor(b / (nbx * nby))]++;
    const total = per.reduce((a, c) => a + c, 0);
    const cuts = [0];
    let sum = 0;
    for (let bz = 0; bz < nbz && cuts.length < n; bz++) {
      const share = (total * cuts.length) / n;
      // Cut below or above this brick layer, whichever leaves the share nearer even.
      if (sum + per[bz] >= share && BRICK * (bz + 1) < dims[2] - 1) {
        cuts.push(BRICK * (share - sum < sum + per[bz] - share && bz > 0 ? bz : bz + 1));
      }
      sum += per[bz];
    }
    cuts.push(dims[2] - 1);
    return cuts.slice(0, -1).map((k, p) => [k, cuts[p + 1]]);
  };
  const make = (name) => {
    const [, kind, workers, balanced, form] = /^(wasm|js|pool(\d+))(b?)(c?)$/.exec(name) || [];
    if (!kind) throw new Error(`unknown target ${name}`);
    const cells = form === 'c';
    const worker = !workers ? new Worker(kind === 'js' ? '/nowasm/web/mc/worker.js' : '/web/mc/worker.js', { type: 'module' })
      : new MeshPool('/web/mc/worker.js', { workers: Number(workers) });
    return { name, worker, balanced: !!balanced, cells, workers: workers ? Number(workers) : 1, gpu: new GpuMesh(gl),
      rounds: [], first: null };
  };
  const ts = targets.map(make);
  const ask = (t, message, transfer = []) => new Promise((resolve) => {
    t.worker.onmessage = (e) => resolve(e.data);
    t.worker.postMessage(message, transfer);
  });
  const load = async (t, iso) => {
    const data = volume.slice();
    const message = { type: 'volume', data, dims, spacing, origin };
    if (t.balanced) t.worker.slabs = balancedSlabs(iso, t.workers);
    return ask(t, message, [data.buffer]);
  };
  // One isovalue as the viewer does it: request, receive, upload (getError waits for the GPU
  // process to take the buffers), hand the buffers back.
  const round = async (t, iso) => {
    const t0 = performance.now();
    const m = await ask(t, { type: 'extract', iso, id: 0, cells: t.cells });
    const t1 = performance.now();
    const parts = m.parts ?? [m];
    if (t.cells) cellTriangles.fill(t.gpu, parts, iso);
    else t.gpu.setParts(parts);
    gl.getError();
    const t2 = performance.now();
    let make = 0;
    if (t.cells) { // wait for the triangles themselves (a readback of one float), made by SwiftShader here
      gl.bindBuffer(gl.COPY_READ_BUFFER, t.gpu.buffers[0]);
      gl.getBufferSubData(gl.COPY_READ_BUFFER, 0, probe);
      gl.bindBuffer(gl.COPY_READ_BUFFER, null);
      make = performance.now() - t2;
    }
    t.worker.postMessage({ type: 'recycle', parts }, meshBuffers(parts));
    return { wall: t2 - t0, upload: t2 - t1, make, own: m.workerMs ?? [m.ms], triangles: m.triangleCount, engine: m.engine };
  };
  const ready = {};
  for (const t of ts) {
    ready[t.name] = await load(t, isovalues[0]);
    t.first = await round(t, isovalues[0]); // the first extraction of the real volume (warm-up on a small one only)
  }
  for (const t of ts) for (const iso of isovalues) { await round(t, iso); await round(t, iso); } // warm up
  const rows = [];
  for (const iso of isovalues) {
    for (const t of ts) if (t.balanced) { await load(t, iso); await round(t, iso); }
    const got = Object.fromEntries(ts.map((t) => [t.name, []]));
    for (let r = 0; r < repeats; r++) for (const t of ts) got[t.name].push(await round(t, iso));
    rows.push({ iso, got });
  }
  // Slider sweeps from the first to the last isovalue, each a new surface, targets in turns.
  const lo = isovalues[0];
  const hi = isovalues[isovalues.length - 1];
  const sweepMs = Object.fromEntries(ts.map((t) => [t.name, []]));
  for (let q = 0; q < sweeps; q++) {
    for (const t of ts) {
      if (t.balanced) continue; // its slabs fit one isovalue only
      const t0 = performance.now();
      for (let s = 0; s < sweep; s++) await round(t, lo + ((hi - lo) * s) / (sweep - 1));
      sweepMs[t.name].push((performance.now() - t0) / sweep);
    }
  }
  const first = Object.fromEntries(ts.map((t) => [t.name, t.first.wall]));
  for (const t of ts) t.worker.terminate();
  return { ready, rows, sweepMs, first };
};

async function timeChromium(sizes, repeats, targets, sweep, sweeps) {
  const { chromium } = await importPlaywright();
  const volumes = new Map();
  const runs = [];
  for (const make of [headVolume, heavyVolume]) {
    for (const n of sizes) {
      const vol = make(n);
      volumes.set(`${vol.name}_${n}`, vol.data);
      runs.push({ key: `${vol.name}_${n}`, n, vol });
    }
  }
  const load0 = loadavg().map((x) => x.toFixed(2)).join(' '); // other work on the machine shows in the figures
  const server = await serve(volumes);
  const browser = await chromium.launch({
    executablePath: '/usr/bin/chromium',
    args: ['--headless', '--no-sandbox', '--use-angle=swiftshader', '--enable-unsafe-swiftshader'],
  });
  try {
    const page = await browser.newPage();
    const base = `http://127.0.0.1:${server.address().port}`;
    await page.goto(`${base}/web/mc/mc.js`);
    console.log(`targets ${targets.join(', ')}, timed in turns round by round in one page;`);
    console.log(`round trip: post extract -> mesh on the GPU (uploaded, getError), best and median of ${repeats};`);
    console.log('upload: its GPU part (median); slabs: each slab\'s extraction in its worker (medians);');
    console.log(`sweep: ms per isovalue over ${sweep} isovalues, median of ${sweeps} sweeps; x1: the first target's median / this one's;`);
    console.log('first: the first extraction of the volume (ms, round trip)');
    console.log("make: cut-cell targets' wait for their triangles after the round trip (median; SwiftShader, not a GPU)");
    console.log('volume size   iso  triangles  target   engine  best_ms  median_ms  upload  slabs_ms         sweep_ms  first    x1    make');
    const pad = (x, n, d = 2) => (x === undefined ? '' : typeof x === 'number' ? x.toFixed(d) : String(x)).padStart(n);
    for (const { key, n, vol } of runs) {
      const got = await page.evaluate(PAGE_TIMING, [`${base}/vol/${key}`, vol.dims, vol.spacing, vol.origin,
        vol.isovalues, repeats, targets, sweep, sweeps]);
      const baseline = targets[0];
      for (const { iso, got: byTarget } of got.rows) {
        for (const name of targets) {
          const rounds = byTarget[name];
          const wall = median(rounds.map((r) => r.wall));
          const slabs = rounds[0].own.map((_, p) => median(rounds.map((r) => r.own[p])).toFixed(2)).join('/');
          const sweepMs = iso === vol.isovalues[0] && got.sweepMs[name].length ? median(got.sweepMs[name]) : undefined;
          const firstMs = iso === vol.isovalues[0] ? got.first[name] : undefined;
          const ratio = median(byTarget[baseline].map((r) => r.wall)) / wall;
          console.log(`${vol.name.padEnd(6)} ${String(n).padStart(4)}  ${String(iso).padStart(4)}  ` +
            `${String(rounds[0].triangles).padStart(9)}  ${name.padEnd(7)}  ${rounds[0].engine.padEnd(6)}  ` +
            `${pad(Math.min(...rounds.map((r) => r.wall)), 7)}  ${pad(wall, 9)}  ${pad(median(rounds.map((r) => r.upload)), 6)}  ` +
            `${slabs.padEnd(15)}  ${pad(sweepMs, 8)}  ${pad(firstMs, 6, 1)}  ${pad(ratio, 5)}  ` +
            `${rounds[0].make ? pad(median(rounds.map((r) => r.make)), 6, 1) : ''}`);
        }
      }
    }
    console.log(`navigator.hardwareConcurrency = ${await page.evaluate(() => navigator.hardwareConcurrency)}; ` +
      `load average at the start ${load0}, at the end ${loadavg().map((x) => x.toFixed(2)).join(' ')}`);
  } finally {
    await browser.close();
    server.close();
  }
}

async function main() {
  const args = process.argv.slice(2);
  if (args[0] === '--chromium') {
    const sizes = (args[1] || '64,128,256').split(',').map(Number);
    const targets = (args[3] || 'wasm,pool2,pool2c').split(',');
    await timeChromium(sizes, Number(args[2] || 10), targets, Number(args[4] || 16), Number(args[5] || 3));
  } else {
    const sizes = (args[0] || '64,128,256').split(',').map((x) => (x === 'ct' ? x : Number(x)));
    await timeNode(sizes, Number(args[1] || 15), (args[2] || 'js,js-c,wasm,wasm-c').split(','));
    console.log(`load average at the end ${loadavg().map((x) => x.toFixed(2)).join(' ')}`);
  }
}

if (import.meta.url === `file://${process.argv[1]}`) main();
