// Extract isosurfaces with web/mc/mc.js and web/mc/wasm.js from the command line, for the Python tests.
//
// usage: node mc_wasm_compare.mjs VOLUME.f32 META.json OUTDIR
//   VOLUME.f32  raw little-endian float32 samples, C-order (z, y, x)
//   META.json   {"dims": [W, H, D], "spacing": [sx, sy, sz], "origin": [ox, oy, oz], "isovalues": [...],
//                "slab": optional [kStart, kEnd] cell layers, "sampleBase": optional cell-id offset}
// writes OUTDIR/<engine>_<n>.positions.f32, .normals.f32, .indices.u32 for engine js and wasm and
// isovalue n, its cut cells (extractCells, with sampleBase) as .cells.u32 and .cases.u8, and OUTDIR/summary.json: per
// engine, the counts per isovalue, the index's lo/hi and whether both engines' brick indices are
// equal, or the error each engine raised ({name, message}); and caseCounts, the case table's
// triangles per code. Each engine's extractions reuse its previous one's buffers.
import { readFileSync, writeFileSync } from 'node:fs';
import { join } from 'node:path';
import * as js from '../../web/mc/mc.js';
import * as wasm from '../../web/mc/wasm.js';

const [volumePath, metaPath, outDir] = process.argv.slice(2);
const meta = JSON.parse(readFileSync(metaPath, 'utf8'));
const bytes = readFileSync(volumePath);
const volume = new Float32Array(bytes.buffer.slice(bytes.byteOffset, bytes.byteOffset + bytes.byteLength));
const summary = {};
const indices = {};
for (const [name, engine] of [['js', js], ['wasm', wasm]]) {
  try {
    const index = engine.buildIndex(volume, meta.dims);
    indices[name] = index;
    const meshes = [];
    let mesh;
    let cells;
    meta.isovalues.forEach((iso, n) => {
      mesh = engine.extract(volume, meta.dims, meta.spacing, meta.origin, iso, index, mesh, meta.slab);
      const stem = join(outDir, `${name}_${n}`);
      writeFileSync(`${stem}.positions.f32`, mesh.positions);
      writeFileSync(`${stem}.normals.f32`, mesh.normals);
      writeFileSync(`${stem}.indices.u32`, mesh.indices);
      const counts = { vertexCount: mesh.vertexCount, triangleCount: mesh.triangleCount };
      cells = engine.extractCells(volume, meta.dims, iso, index, cells, meta.slab, { sampleBase: meta.sampleBase ?? 0 });
      writeFileSync(`${stem}.cells.u32`, cells.cells);
      writeFileSync(`${stem}.cases.u8`, cells.cases);
      meshes.push({ iso, ...counts, cells: { counts: Array.from(cells.counts), cellCount: cells.cellCount, triangleCount: cells.triangleCount } });
    });
    summary[name] = { meshes, lo: index.lo, hi: index.hi };
  } catch (e) {
    summary[name] = { error: { name: e.name, message: e.message } };
  }
}
if (indices.js && indices.wasm) {
  const same = (a, b) => a.length === b.length && a.every((x, q) => Object.is(x, b[q]));
  summary.sameIndex = same(indices.js.min, indices.wasm.min) && same(indices.js.max, indices.wasm.max) &&
    same(indices.js.bricks, indices.wasm.bricks);
}
summary.caseCounts = Array.from(js.caseTable.counts); // triangles per case code
writeFileSync(join(outDir, 'summary.json'), JSON.stringify(summary));
