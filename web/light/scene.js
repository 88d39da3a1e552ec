// The bake's scene (the `scene` JSON in grid.exr) read into what the viewer draws and lights.

import { scale, add } from '../gl/math.js';

/** A scene the page cannot read: the message names the field. */
export class SceneError extends Error {
  constructor(message) {
    super(message);
    this.name = 'SceneError';
  }
}

// The highlight is the page's own (the bake's materials are Lambertian): view settings, not scene fields.
export const SPECULAR = 0.25;
export const SHININESS = 40;

/** `obj[key]` as three finite numbers, or a SceneError naming `path`. */
function vec3(obj, key, path) {
  const v = obj?.[key];
  if (!Array.isArray(v) || v.length !== 3 || !v.every((x) => typeof x === 'number' && Number.isFinite(x))) {
    throw new SceneError(`the grid file's scene has no ${path}${key} (three numbers), got ${JSON.stringify(v)}`);
  }
  return v.slice();
}

/** `obj[key]` as an object, or a SceneError naming `path`. */
function part(obj, key, path = '') {
  const v = obj?.[key];
  if (!v || typeof v !== 'object' || Array.isArray(v)) throw new SceneError(`the grid file's scene has no ${path}${key}`);
  return v;
}

/**
 * Read the light, the object material and the frame from the scene JSON, worker/scene.py's
 * `Scene.to_json()` (its pydantic model is the schema; no other names, no defaults): `light`
 * {corner, u, v, normal, area, radiance} (world xyz, normal into the box, area in world units^2,
 * Le in W/(sr m^2)), `object` {albedo, transmission}, and the `up` and `forward` unit axes.
 * `solidSign` is -1 where `settings.solid` is 'below' (the object is f < iso, its normals +grad f),
 * 1 where it is 'above' or absent (a file baked before the setting).
 *
 * @param {object} json   the parsed scene
 * @throws {SceneError} naming the first field missing or malformed
 */
export function readScene(json) {
  if (!json || typeof json !== 'object') throw new SceneError('the grid file holds no scene');
  const light = part(json, 'light');
  const object = part(json, 'object');
  const corner = vec3(light, 'corner', 'light.');
  const edgeU = vec3(light, 'u', 'light.');
  const edgeV = vec3(light, 'v', 'light.');
  const area = light.area;
  if (typeof area !== 'number' || !(area > 0)) throw new SceneError(`the grid file's scene has no light.area (> 0), got ${JSON.stringify(area)}`);
  const solid = json.settings?.solid ?? 'above';
  if (solid !== 'above' && solid !== 'below') throw new SceneError(`the grid file's scene has settings.solid ${JSON.stringify(solid)}, not 'above' or 'below'`);
  return {
    solidSign: solid === 'below' ? -1 : 1,
    up: vec3(json, 'up', ''),
    depth: vec3(json, 'forward', ''),
    light: {
      corner, edgeU, edgeV, area,
      normal: vec3(light, 'normal', 'light.'),
      centre: add(corner, scale(add(edgeU, edgeV), 0.5)),
      radiance: vec3(light, 'radiance', 'light.'),
    },
    material: {
      albedo: vec3(object, 'albedo', 'object.'),
      transmission: vec3(object, 'transmission', 'object.'),
      specular: SPECULAR,
      shininess: SHININESS,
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
