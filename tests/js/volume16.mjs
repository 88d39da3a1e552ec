// The small sample types, brick skipping and the coarse level in node, for tests/test_web_volume16.py.
//
// usage: node volume16.mjs VOLUME.f32 META.json OUTDIR
//   VOLUME.f32  raw little-endian float32 values, C-order (z, y, x)
//   META.json   {"dims", "spacing", "origin", "isovalues", "stored": "u16"|"u8", "scale", "offset",
//                "factor": the coarse level's}
// For each engine (js, wasm) and isovalue, OUTDIR/summary.json holds the meshes (positions, normals, indices
// as arrays) of: the float32 values ("f32"); the stored samples, round((value - offset) / scale)
// in a Uint16Array or Uint8Array, at the isovalue mapped as the worker maps it ("stored"); the
// float32 values with every brick marked cut, so nothing is skipped ("noSkip"); and the coarse
// level of `factor` (coarse.js) of the stored samples ("coarse", with its dims, spacing, origin).
import { readFileSync, writeFileSync } from 'node:fs';
import { join } from 'node:path';
import * as js from '../../web/mc/mc.js';
import * as wasm from '../../web/mc/wasm.js';
import { downsample } from '../../web/mc/coarse.js';
import { toSamples } from '../../web/mc/volume.js';

const [volumePath, metaPath, outDir] = process.argv.slice(2);
const meta = JSON.parse(readFileSync(metaPath, 'utf8'));
const bytes = readFileSync(volumePath);
const values = new Float32Array(bytes.buffer.slice(bytes.byteOffset, bytes.byteOffset + bytes.byteLength));
const Stored = { u16: Uint16Array, u8: Uint8Array }[meta.stored];
const stored = Stored.from(values, (v) => Math.round((v - meta.offset) / meta.scale));
const frame = { dims: meta.dims, spacing: meta.spacing, origin: meta.origin, scale: meta.scale, offset: meta.offset };
const level = downsample({ ...frame, data: stored }, meta.factor);

const plain = (m) => ({ positions: Array.from(m.positions), normals: Array.from(m.normals), indices: Array.from(m.indices) });
const out = { coarseFrame: { dims: level.dims, spacing: level.spacing, origin: level.origin } };
for (const [name, engine] of [['js', js], ['wasm', wasm]]) {
  const fIndex = engine.buildIndex(values, meta.dims);
  const all = { ...fIndex, min: fIndex.min.map(() => -Infinity), max: fIndex.max.map(() => Infinity) };
  const sIndex = engine.buildIndex(stored, meta.dims);
  const cIndex = engine.buildIndex(level.data, level.dims);
  out[name] = meta.isovalues.map((iso) => ({
    f32: plain(engine.extract(values, meta.dims, meta.spacing, meta.origin, iso, fIndex)),
    noSkip: plain(engine.extract(values, meta.dims, meta.spacing, meta.origin, iso, all)),
    stored: plain(engine.extract(stored, meta.dims, meta.spacing, meta.origin, toSamples(frame, iso), sIndex)),
    coarse: plain(engine.extract(level.data, level.dims, level.spacing, level.origin, toSamples(frame, iso), cIndex)),
    cutBricks: fIndex.min.filter((lo, b) => lo <= iso && fIndex.max[b] > iso).length,
    bricks: fIndex.min.length,
  }));
}
writeFileSync(join(outDir, 'summary.json'), JSON.stringify(out));
