// The bake's scene (the `scene` JSON in grid.exr) read into what the viewer draws and lights.

import { cross, dot, length, normalize, scale, sub, add } from './math.js';

const AXES = { '+x': [1, 0, 0], '-x': [-1, 0, 0], '+y': [0, 1, 0], '-y': [0, -1, 0], '+z': [0, 0, 1], '-z': [0, 0, -1] };

function pick(obj, names, fallback) {
  for (const n of names) if (obj && obj[n] !== undefined && obj[n] !== null) return obj[n];
  return fallback;
}

function rgb(v, fallback) {
  if (v === undefined || v === null) return fallback;
  if (typeof v === 'number') return [v, v, v];
  return [Number(v[0]), Number(v[1]), Number(v[2])];
}

/**
 * Read the light, the object material and the frame from the scene JSON.
 *
 * Reads worker/scene.py's `Scene.to_json()`: `light` {corner, u, v, radiance} (world xyz, Le in
 * W/(sr m^2)), `object` {albedo, transmission}, `up` and `forward` axis vectors. Optional
 * `specular` and `shininess` on the material set the view-dependent highlight.
 *
 * @param {object} json   the parsed scene
 * @param {{lo: number[], hi: number[]}} box  world bounds to fall back on (walls or volume)
 */
export function readScene(json, box) {
  // `up` is a unit axis vector or a name like '+z'; `forward` (the depth axis) may be given.
  const upJson = pick(json, ['up'], null) ?? pick(json?.settings, ['up'], '+z');
  const up = Array.isArray(upJson) ? upJson.map(Number) : (AXES[upJson] ?? AXES['+z']);
  const a = up.findIndex((x) => x !== 0);
  let depth = [0, 0, 0];
  depth[(a + 2) % 3] = 1;
  if (Array.isArray(json?.forward)) depth = json.forward.map(Number);
  const lightJson = pick(json, ['light'], null) ?? (Array.isArray(json?.lights) ? json.lights[0] : null) ?? {};
  const centre = scale(add(box.lo, box.hi), 0.5);
  const size = sub(box.hi, box.lo);
  let corner = pick(lightJson, ['corner', 'origin', 'position'], null);
  let edges = pick(lightJson, ['edges'], null);
  let eu = pick(lightJson, ['edge_u', 'u', 'edge1', 'e1', 'edge0'], edges ? edges[0] : null);
  let ev = pick(lightJson, ['edge_v', 'v', 'edge2', 'e2', 'edge1'], edges ? edges[1] : null);
  if (!corner || !eu || !ev) {
    // No light in the file: a quarter-size square under the ceiling.
    const r = [0, 0, 0]; r[(a + 1) % 3] = size[(a + 1) % 3] * 0.25;
    const d = [0, 0, 0]; d[(a + 2) % 3] = size[(a + 2) % 3] * 0.25;
    const top = up[a] > 0 ? box.hi[a] : box.lo[a];
    corner = [...centre]; corner[a] = top - 1e-4 * size[a] * up[a];
    corner = sub(corner, scale(add(r, d), 0.5));
    eu = r; ev = d;
  }
  corner = corner.map(Number); eu = eu.map(Number); ev = ev.map(Number);
  let n = normalize(cross(eu, ev));
  const lightCentre = add(corner, scale(add(eu, ev), 0.5));
  if (dot(n, sub(centre, lightCentre)) < 0) n = scale(n, -1); // emits into the box
  const matJson = pick(json, ['object_material', 'material', 'object'], {}) ?? {};
  const mat = matJson.material ?? matJson;
  return {
    up, depth,
    light: {
      corner, edgeU: eu, edgeV: ev, normal: n, centre: lightCentre,
      area: length(cross(eu, ev)),
      radiance: rgb(pick(lightJson, ['radiance', 'Le', 'emission'], null), [10, 10, 10]),
    },
    material: {
      albedo: rgb(pick(mat, ['albedo', 'reflectance', 'color'], null), [0.7, 0.7, 0.7]),
      transmission: rgb(pick(mat, ['transmission', 'transmittance'], null), [0, 0, 0]),
      specular: Number(pick(mat, ['specular', 'ks'], 0.25)),
      shininess: Number(pick(mat, ['shininess', 'exponent'], 40)),
    },
  };
}

/**
 * Stratified points on the light rectangle, ordered so that every prefix of 4 points holds one
 * point per quadrant (progressive refinement stays stratified).
 *
 * @param {number} side  strata per edge (side*side points; even)
 * @param {() => number} random  uniform [0, 1) generator
 * @returns {number[][]} world xyz points
 */
export function lightSamplePoints(light, side, random) {
  const cells = [];
  const half = side / 2;
  // Visit the cells of each quadrant in the same order, interleaving the quadrants.
  for (let k = 0; k < half * half; k++) {
    const ci = k % half;
    const cj = Math.floor(k / half);
    for (const [qi, qj] of [[0, 0], [1, 1], [1, 0], [0, 1]]) cells.push([qi * half + ci, qj * half + cj]);
  }
  return cells.map(([i, j]) => {
    const s = (i + random()) / side;
    const t = (j + random()) / side;
    return add(light.corner, add(scale(light.edgeU, s), scale(light.edgeV, t)));
  });
}

/** A small seeded generator (mulberry32) so the light samples are reproducible. */
export function seededRandom(seed) {
  let a = seed >>> 0;
  return () => {
    a = (a + 0x6d2b79f5) >>> 0;
    let t = a;
    t = Math.imul(t ^ (t >>> 15), t | 1);
    t ^= t + Math.imul(t ^ (t >>> 7), t | 61);
    return ((t ^ (t >>> 14)) >>> 0) / 4294967296;
  };
}
