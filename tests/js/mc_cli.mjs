// Extract isosurfaces with web/mc/mc.js from the command line, for the Python tests.
//
// usage: node mc_cli.mjs VOLUME.f32 META.json OUTDIR
//   VOLUME.f32  raw little-endian float32 samples, C-order (z, y, x)
//   META.json   {"dims": [W, H, D], "spacing": [sx, sy, sz], "origin": [ox, oy, oz], "isovalues": [...],
//                "slab": optional [kStart, kEnd] cell layers}
// writes OUTDIR/mesh_<n>.positions.f32, .normals.f32, .indices.u32 for isovalue n, and
// OUTDIR/summary.json with the counts; each extraction reuses the previous one's buffers.
import { readFileSync, writeFileSync } from 'node:fs';
import { join } from 'node:path';
import { buildIndex, extract } from '../../web/mc/mc.js';

const [volumePath, metaPath, outDir] = process.argv.slice(2);
const meta = JSON.parse(readFileSync(metaPath, 'utf8'));
const bytes = readFileSync(volumePath);
const volume = new Float32Array(bytes.buffer.slice(bytes.byteOffset, bytes.byteOffset + bytes.byteLength));
const index = buildIndex(volume, meta.dims);
const summary = [];
let mesh;
meta.isovalues.forEach((iso, n) => {
  mesh = extract(volume, meta.dims, meta.spacing, meta.origin, iso, index, mesh, meta.slab);
  const stem = join(outDir, `mesh_${n}`);
  writeFileSync(`${stem}.positions.f32`, mesh.positions);
  writeFileSync(`${stem}.normals.f32`, mesh.normals);
  writeFileSync(`${stem}.indices.u32`, mesh.indices);
  summary.push({ iso, vertexCount: mesh.vertexCount, triangleCount: mesh.triangleCount });
});
writeFileSync(join(outDir, 'summary.json'), JSON.stringify(summary));
