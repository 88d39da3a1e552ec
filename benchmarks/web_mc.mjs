// Time web/mc.js per isovalue on synthetic head-like volumes (node).
//
// usage: node benchmarks/web_mc.mjs [sizes=64,128,256] [repeats=15] [workers=1]
// The field is a ball whose shell is folded by a gyroid and roughened by a few random low
// frequency waves, a stand-in for an MRI head's brain / skull surfaces. Prints the index build
// time and the median (and min) extraction ms for three isovalues per size. With workers > 1 the
// cell layers are split into that many z slabs, one worker thread each (the volume shared), and
// the time is from posting the isovalue to holding every slab's mesh, copies included.
import { Worker, isMainThread, parentPort, workerData } from 'node:worker_threads';
import { BRICK, buildIndex, extract } from '../web/mc.js';
import { seededRandom } from '../web/scene.js';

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

function median(xs) {
  const s = [...xs].sort((a, b) => a - b);
  return s[Math.floor(s.length / 2)];
}

/** Cell-layer slabs [kStart, kEnd] splitting D - 1 layers in `count`, starts on brick layers. */
function zSlabs(D, count) {
  const cuts = Array.from({ length: count + 1 }, (_, p) =>
    p === count ? D - 1 : BRICK * Math.round(((D - 1) * p) / count / BRICK));
  return cuts.slice(0, -1).map((k, p) => [k, cuts[p + 1]]);
}

/** A worker thread's loop: extract its slab of the shared volume for every isovalue posted. */
function serveSlab() {
  const { shared, dims, slab } = workerData;
  const volume = new Float32Array(shared);
  const index = buildIndex(volume, dims);
  let mesh;
  parentPort.on('message', (iso) => {
    mesh = extract(volume, dims, [1, 1, 1], [0, 0, 0], iso, index, mesh, slab);
    const copies = [mesh.positions.slice(), mesh.normals.slice(), mesh.indices.slice()];
    parentPort.postMessage({ triangles: mesh.triangleCount, vertices: mesh.vertexCount, copies },
      copies.map((a) => a.buffer));
  });
  parentPort.postMessage('ready');
}

async function timeSlabWorkers(n, count, isovalues, repeats) {
  const shared = new SharedArrayBuffer(4 * n * n * n);
  new Float32Array(shared).set(headLikeVolume(n));
  const workers = zSlabs(n, count).map((slab) =>
    new Worker(new URL(import.meta.url), { workerData: { shared, dims: [n, n, n], slab } }));
  const next = (w) => new Promise((resolve) => w.once('message', resolve));
  await Promise.all(workers.map(next));
  const round = async (iso) => {
    const replies = workers.map(next);
    workers.forEach((w) => w.postMessage(iso));
    return Promise.all(replies);
  };
  for (const iso of isovalues) await round(iso); // warm up
  for (const iso of isovalues) {
    const times = [];
    let replies;
    for (let r = 0; r < repeats; r++) {
      const t0 = performance.now();
      replies = await round(iso);
      times.push(performance.now() - t0);
    }
    const sum = (key) => replies.reduce((a, m) => a + m[key], 0);
    console.log(`${String(n).padEnd(6)} ${String(count).padStart(7)}  ${iso.toFixed(2)}  ` +
      `${median(times).toFixed(2).padStart(9)}  ${Math.min(...times).toFixed(2).padStart(6)}  ` +
      `${String(sum('vertices')).padStart(8)}  ${String(sum('triangles')).padStart(9)}`);
  }
  await Promise.all(workers.map((w) => w.terminate()));
}

async function main() {
  const sizes = (process.argv[2] || '64,128,256').split(',').map(Number);
  const repeats = Number(process.argv[3] || 15);
  const count = Number(process.argv[4] || 1);
  if (count > 1) {
    console.log('size   workers  iso   median_ms  min_ms  vertices  triangles');
    for (const n of sizes) await timeSlabWorkers(n, count, [0.15, 0.3, 0.45], repeats);
    return;
  }
  const isovalues = [0.15, 0.3, 0.45];
  // cpu_ms (this thread's CPU time) is steadier than wall time on a shared, busy machine.
  console.log('size   index_ms  iso   median_ms  min_ms  cpu_ms  vertices  triangles');
  for (const n of sizes) {
    const volume = headLikeVolume(n);
    const dims = [n, n, n];
    const spacing = [1, 1, 1];
    const origin = [0, 0, 0];
    const builds = [];
    let index;
    for (let r = 0; r < 5; r++) {
      const t0 = performance.now();
      index = buildIndex(volume, dims);
      builds.push(performance.now() - t0);
    }
    let mesh;
    for (const iso of isovalues) mesh = extract(volume, dims, spacing, origin, iso, index, mesh); // warm up
    for (const iso of isovalues) {
      const times = [];
      const cpu = [];
      for (let r = 0; r < repeats; r++) {
        const c0 = process.cpuUsage();
        const t0 = performance.now();
        mesh = extract(volume, dims, spacing, origin, iso, index, mesh);
        times.push(performance.now() - t0);
        const c = process.cpuUsage(c0);
        cpu.push((c.user + c.system) / 1000);
      }
      console.log(`${String(n).padEnd(6)} ${median(builds).toFixed(1).padStart(8)}  ${iso.toFixed(2)}  ` +
        `${median(times).toFixed(2).padStart(9)}  ${Math.min(...times).toFixed(2).padStart(6)}  ` +
        `${median(cpu).toFixed(1).padStart(6)}  ` +
        `${String(mesh.vertexCount).padStart(8)}  ${String(mesh.triangleCount).padStart(9)}`);
    }
  }
}

if (!isMainThread) serveSlab();
else if (import.meta.url === `file://${process.argv[1]}`) main();
