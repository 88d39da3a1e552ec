// WebGL2 drawing: the isosurface, the Cornell box walls, the light, and live area-light shadows.
//
// Direct light is computed per fragment from a set of N stratified points on the light rectangle;
// each point has six depth faces (a cube map laid out in a 2D texture array, storing
// distance/far), rendered a few points per frame after each new mesh. While the view rests, the
// frames of fresh sets (new jitter in every stratum, sub-pixel camera jitter) are averaged in
// linear radiance (progressive refinement), so penumbrae and edges converge without banding; a new
// surface, camera, size or setting restarts the average. All positions are world xyz.

import { lookAt, multiply, perspective, sub, length, normalize, cross, add, scale } from './math.js';
import { denoiseWalls } from './walls.js';
import { bracketLevels } from './loader.js';
import { CELL_BUCKETS, caseTable } from './mc.js';

export class WebGLUnavailableError extends Error {
  constructor(message) {
    super(message);
    this.name = 'WebGLUnavailableError';
  }
}

export const MAX_LIGHT_POINTS = 16;
/** Guards of shadow lookups on the isosurface against acne, in texels of a shadow face at the
 * point's distance: normal offset, depth bias, depth bias per unit slope (tan of the angle between
 * normal and light), and the largest slope used. */
export const ACNE = { normal: 0.25, bias: 1.0, slope: 1.0, maxSlope: 6.0 };

const SHADE_GLSL = `
#define PI 3.14159265
#define MAXL ${MAX_LIGHT_POINTS}
#define ACNE_NORMAL_TEXELS ${ACNE.normal.toFixed(3)}
#define ACNE_BIAS_TEXELS ${ACNE.bias.toFixed(3)}
#define ACNE_SLOPE_TEXELS ${ACNE.slope.toFixed(3)}
#define ACNE_MAX_SLOPE ${ACNE.maxSlope.toFixed(3)}
uniform highp sampler2DArrayShadow uShadow;
uniform int uLightCount;
uniform vec3 uLightPts[MAXL];
uniform vec3 uLightN;
uniform vec3 uLe;
uniform float uLightArea;
uniform float uShadowFar;
uniform float uShadowTexel;   // 2 / map size: a face texel's width at unit distance

// Visibility of light point l from world point p (1 lit, 0 shadowed), filtered 2x2 by the sampler;
// biasTexels moves the compared depth toward the light (in texels at p's distance).
float visibility(int l, vec3 p, float biasTexels) {
  vec3 d = p - uLightPts[l];
  vec3 ad = abs(d);
  float major, u, v, s;
  int axis;
  if (ad.x >= ad.y && ad.x >= ad.z) { axis = 0; major = ad.x; s = d.x; u = d.y; v = d.z; }
  else if (ad.y >= ad.z) { axis = 1; major = ad.y; s = d.y; u = d.z; v = d.x; }
  else { axis = 2; major = ad.z; s = d.z; u = d.x; v = d.y; }
  int face = axis * 2 + (s > 0.0 ? 0 : 1);
  float dist = length(d);
  float ref = (dist - biasTexels * uShadowTexel * dist) / uShadowFar;
  return texture(uShadow, vec4(0.5 * u / major + 0.5, 0.5 * v / major + 0.5, float(l * 6 + face), ref));
}

// Lo from the area light at p: albedo/pi * E_front + transmission/pi * E_back, with a Phong
// lobe (normalised, exponent shin, weight ks) seen from direction wo. n is the unit normal.
// acne: 1 where p's own surface is in the shadow maps (the isosurface), 0 for receivers that cast
// no shadow (walls). Against acne the compared depth moves toward the light by a slope-scaled bias
// (it ignores only occluders within a few texels of p) and p by a small normal offset (which moves
// the whole shadow, so it is kept small: larger ones lit the contact shadows of nearby surfaces).
vec3 areaLight(vec3 p, vec3 n, vec3 wo, vec3 albedo, vec3 trans, float ks, float shin, float acne, out vec3 spec) {
  float Ef = 0.0, Eb = 0.0, S = 0.0;
  for (int l = 0; l < MAXL; l++) {
    if (l >= uLightCount) break;
    vec3 wi = uLightPts[l] - p;
    float d2 = dot(wi, wi);
    wi *= inversesqrt(d2);
    float cl = dot(uLightN, -wi);
    if (cl <= 0.0) continue;
    float cn = dot(n, wi);
    float texel = uShadowTexel * sqrt(d2);
    float acn = abs(cn);
    float slope = min(sqrt(max(1.0 - acn * acn, 0.0)) / max(acn, 1e-3), ACNE_MAX_SLOPE);
    float off = acne * ACNE_NORMAL_TEXELS * texel;
    float V = visibility(l, p + n * (cn >= 0.0 ? off : -off), acne * (ACNE_BIAS_TEXELS + ACNE_SLOPE_TEXELS * slope));
    float g = cl / d2 * V;
    if (cn >= 0.0) {
      Ef += g * cn;
      S += g * cn * pow(max(dot(reflect(-wi, n), wo), 0.0), shin);
    } else {
      Eb -= g * cn;
    }
  }
  float w = uLightArea / float(max(uLightCount, 1));
  spec = uLe * w * S * ks * (shin + 2.0) / (2.0 * PI);
  return uLe * w * (albedo / PI * Ef + trans / PI * Eb);
}
`;

// The hybrid view's indirect light at a surface point: the file's per-level ambient cubes
// (worker/levelcubes.py) where it has them, else the grid's indirect part. The cubes of two baked
// levels sit in two slots, an RGB16F 3D texture each, w x h x 6 (d + 2) (204 texels deep at the
// bake's default 32, within WebGL2's least 3D size of 256): bin b is the slab of z texels from
// b (d + 2), one copy of its edge slice on either side, so the trilinear filter never blends two
// bins (clamping z into the slab does the rest).
const INDIRECT_GLSL = `
uniform highp sampler3D uGridIndirect;
uniform vec3 uGridOrigin, uGridSpacing, uGridDims;
uniform bool uHasLevels;
uniform highp sampler3D uLevels0, uLevels1;
uniform vec3 uLevelOrigin, uLevelSpacing, uLevelDims;
uniform vec2 uLevelWeight;    // blend of the levels in slots 0 and 1, (1 - t, t) or (1, 0)

// A(x, n) = sum_b u_b(n) V_b(x) of one slot at texel coordinate s (texel centres on grid points);
// u holds u_b for the three bins n faces (the other three have u_b = 0 and are not fetched).
vec3 ambientCube(highp sampler3D cubes, vec3 s, vec3 n, vec3 u) {
  float slab = uLevelDims.z + 2.0;
  vec2 xy = (s.xy + 0.5) / uLevelDims.xy;                 // x, y: clamp to edge by the sampler
  float z = clamp(s.z, 0.0, uLevelDims.z - 1.0) + 1.5;    // z: clamped inside the slab
  vec3 L = vec3(0.0);
  for (int a = 0; a < 3; a++) {
    if (u[a] <= 0.0) continue;
    float b = float(2 * a + (n[a] >= 0.0 ? 0 : 1));
    L += u[a] * texture(cubes, vec3(xy, (b * slab + z) / (6.0 * slab))).rgb;
  }
  return L;
}

// p world xyz, n the level set's unit normal (out of f > iso, not turned toward the eye).
vec3 indirectLight(vec3 p, vec3 n) {
  if (!uHasLevels) return texture(uGridIndirect, ((p - uGridOrigin) / uGridSpacing + 0.5) / uGridDims).rgb;
  vec3 u = n * n;                                          // max(0, n . a_b)^2 of the bins n faces
  float su = u.x + u.y + u.z;
  u = su > 0.0 ? u / su : u;
  vec3 s = (p - uLevelOrigin) / uLevelSpacing;
  vec3 L = vec3(0.0);
  if (uLevelWeight.x > 0.0) L += uLevelWeight.x * ambientCube(uLevels0, s, n, u);
  if (uLevelWeight.y > 0.0) L += uLevelWeight.y * ambientCube(uLevels1, s, n, u);
  return L;
}
`;

const TONE_GLSL = `
uniform float uExposure;
uniform bool uToneHere;   // tone map in this pass (no accumulation target) or leave linear
vec3 aces(vec3 x) {
  return clamp((x * (2.51 * x + 0.03)) / (x * (2.43 * x + 0.59) + 0.14), 0.0, 1.0);
}
vec4 display(vec3 L) {
  return vec4(pow(aces(L * uExposure), vec3(1.0 / 2.2)), 1.0);
}
`;

// The volume on the GPU: an R32F 3D texture, texel (i, j, k) = sample (i, j, k), read with
// texelFetch only (no filtering: exact samples), and isosurface vertices placed from it. A vertex
// on the edge from sample p0 along axis sits where the volume, linear along the edge, crosses
// uIso; its normal is mc.js's: central differences (one-sided at the border) at the edge's two
// samples, per world unit, interpolated to the vertex and negated (along -grad f; where the
// gradient vanishes, the edge's direction, against the side where f rises). World xyz.
const VOLUME_GLSL = `
uniform highp sampler3D uVolume;
uniform ivec3 uVolDims;
uniform vec3 uVolOrigin, uVolSpacing;
uniform float uIso;
float sampleAt(ivec3 p) { return texelFetch(uVolume, p, 0).r; }
ivec3 sampleCoords(uint s) {
  uint W = uint(uVolDims.x), H = uint(uVolDims.y);
  return ivec3(int(s % W), int((s / W) % H), int(s / (W * H)));
}
vec3 gradientAt(ivec3 p) {
  ivec3 hi = min(p + 1, uVolDims - 1), lo = max(p - 1, 0);
  vec3 d = vec3(sampleAt(ivec3(hi.x, p.y, p.z)) - sampleAt(ivec3(lo.x, p.y, p.z)),
                sampleAt(ivec3(p.x, hi.y, p.z)) - sampleAt(ivec3(p.x, lo.y, p.z)),
                sampleAt(ivec3(p.x, p.y, hi.z)) - sampleAt(ivec3(p.x, p.y, lo.z)));
  return d / (vec3(hi - lo) * uVolSpacing);
}
void placeOnEdge(ivec3 p0, int axis, out vec3 pos, out vec3 normal) {
  ivec3 step = ivec3(axis == 0 ? 1 : 0, axis == 1 ? 1 : 0, axis == 2 ? 1 : 0);
  float f0 = sampleAt(p0), f1 = sampleAt(p0 + step);
  float t = (uIso - f0) / (f1 - f0);
  pos = uVolOrigin + (vec3(p0) + t * vec3(step)) * uVolSpacing;
  vec3 g = mix(gradientAt(p0), gradientAt(p0 + step), t);
  float len2 = dot(g, g);
  normal = len2 > 0.0 ? -g * inversesqrt(len2) : (f1 > f0 ? -1.0 : 1.0) * vec3(step);
}
`;

// The triangles of cut cells (mc.js's extractCells), drawn as points into transform feedback, a
// draw per bucket of cells with uTriangles triangles each: vertex gl_VertexID is corner q of cell
// uFirst + gl_VertexID / (3 uTriangles) of the cell textures (row-major, CELL_ROW wide), and lies
// on the case table's edge e = 4 axis + n of corner q, from the cell's corner whose other two
// offsets are n's bits (mc.js's EDGE_OWNER). uCells: each cell's corner-0 sample; uCodes: its
// case code.
const CELL_ROW = 2048;
const CELL_TRIANGLES_VS = `#version 300 es
${VOLUME_GLSL}
uniform highp usampler2D uCaseEdges;  // R8UI, 16 x 256: texel (q, code) = the edge of corner q
uniform highp usampler2D uCells;      // R32UI, ${CELL_ROW} wide
uniform highp usampler2D uCodes;      // R8UI, the same layout
uniform int uFirst, uTriangles;
out vec3 vPos;
out vec3 vNormal;
void main() {
  uint per = 3u * uint(uTriangles);
  uint c = uint(uFirst) + uint(gl_VertexID) / per;
  int q = int(uint(gl_VertexID) % per);
  ivec2 at = ivec2(int(c % ${CELL_ROW}u), int(c / ${CELL_ROW}u));
  uint cell = texelFetch(uCells, at, 0).r;
  int e = int(texelFetch(uCaseEdges, ivec2(q, int(texelFetch(uCodes, at, 0).r)), 0).r);
  int axis = e / 4, n = e - 4 * axis;
  ivec3 off = axis == 0 ? ivec3(0, n & 1, n >> 1) : axis == 1 ? ivec3(n & 1, 0, n >> 1) : ivec3(n & 1, n >> 1, 0);
  placeOnEdge(sampleCoords(cell) + off, axis, vPos, vNormal);
  gl_Position = vec4(0.0, 0.0, 0.0, 1.0);
}`;

/** This context's renderer as the browser names it (the unmasked name where it tells it). */
export function rendererName(gl) {
  const info = gl.getExtension('WEBGL_debug_renderer_info');
  return String(gl.getParameter(info ? info.UNMASKED_RENDERER_WEBGL : gl.RENDERER));
}

/** Renderers that rasterise on the CPU (where work moved to the "GPU" lands on the CPU again). */
const SOFTWARE_RENDERERS = /swiftshader|llvmpipe|softpipe|lavapipe|software|basic render/i;

/**
 * The volume's samples as an R32F 3D texture (texel (i, j, k) = sample), or null where its dims
 * pass MAX_3D_TEXTURE_SIZE or the GPU has no room for it (with a console warning).
 * @param {{data: Float32Array, dims: number[]}} volume  C-order (z, y, x) samples, dims [W, H, D]
 */
export function volumeTexture(gl, volume) {
  if (!volume || !volume.data) return null;
  const [W, H, D] = volume.dims;
  const max = gl.getParameter(gl.MAX_3D_TEXTURE_SIZE);
  if (Math.max(W, H, D) > max) {
    console.warn(`the volume (${W}x${H}x${D}) is over this GPU's 3D texture size ${max}: surface vertices are placed on the CPU`);
    return null;
  }
  while (gl.getError() !== gl.NO_ERROR) { /* clear earlier errors */ }
  const t = gl.createTexture();
  gl.bindTexture(gl.TEXTURE_3D, t);
  gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
  gl.texImage3D(gl.TEXTURE_3D, 0, gl.R32F, W, H, D, 0, gl.RED, gl.FLOAT, volume.data);
  gl.texParameteri(gl.TEXTURE_3D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
  gl.texParameteri(gl.TEXTURE_3D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
  for (const w of [gl.TEXTURE_WRAP_S, gl.TEXTURE_WRAP_T, gl.TEXTURE_WRAP_R]) gl.texParameteri(gl.TEXTURE_3D, w, gl.CLAMP_TO_EDGE);
  if (gl.getError() !== gl.NO_ERROR) {
    console.warn('no room on the GPU for the volume texture: surface vertices are placed on the CPU');
    gl.deleteTexture(t);
    return null;
  }
  return t;
}

/** The uniforms of VOLUME_GLSL: the volume texture (unit 5), its frame, the isovalue. */
function bindVolumeUniforms(gl, u, texture, volume, iso) {
  gl.activeTexture(gl.TEXTURE5);
  gl.bindTexture(gl.TEXTURE_3D, texture);
  gl.uniform1i(u.uVolume, 5);
  gl.uniform3i(u.uVolDims, volume.dims[0], volume.dims[1], volume.dims[2]);
  gl.uniform3fv(u.uVolOrigin, volume.origin);
  gl.uniform3fv(u.uVolSpacing, volume.spacing);
  gl.uniform1f(u.uIso, iso);
}

// Transform feedback only: nothing is rasterised.
const CAPTURE_FS = `#version 300 es
precision highp float;
out vec4 outColor;
void main() { outColor = vec4(0.0); }`;

/**
 * Run `draw()` (point draws of a program whose varyings are captured) with transform feedback
 * `feedback` writing varying i into `outputs[i]`, nothing rasterised; unbinds all after.
 */
function capture(gl, feedback, outputs, draw) {
  gl.bindTransformFeedback(gl.TRANSFORM_FEEDBACK, feedback);
  outputs.forEach((buffer, i) => gl.bindBufferBase(gl.TRANSFORM_FEEDBACK_BUFFER, i, buffer));
  gl.enable(gl.RASTERIZER_DISCARD);
  gl.beginTransformFeedback(gl.POINTS);
  draw();
  gl.endTransformFeedback();
  gl.disable(gl.RASTERIZER_DISCARD);
  outputs.forEach((_, i) => gl.bindBufferBase(gl.TRANSFORM_FEEDBACK_BUFFER, i, null));
  gl.bindTransformFeedback(gl.TRANSFORM_FEEDBACK, null);
}

/** A buffer's first `length` floats, read back from the GPU. */
function readFloats(gl, buffer, length) {
  const out = new Float32Array(length);
  gl.bindBuffer(gl.COPY_READ_BUFFER, buffer);
  gl.getBufferSubData(gl.COPY_READ_BUFFER, 0, out);
  gl.bindBuffer(gl.COPY_READ_BUFFER, null);
  return out;
}

/**
 * Isosurface triangles made on the GPU from cut cells (mc.js's extractCells, the viewer's default
 * where the volume fits a texture): the CPU only finds the cut cells; CELL_TRIANGLES_VS places the
 * vertices and normals from the volume texture, captured by transform feedback into a GpuMesh's
 * position and normal buffers as a triangle list (3 vertices a triangle, no index).
 */
export class CellTriangles {
  /**
   * @param {WebGL2RenderingContext} gl
   * @param {{dims: number[], spacing: number[], origin: number[]}} volume  its frame (world xyz)
   * @param {WebGLTexture} texture  the volume's samples (volumeTexture)
   */
  constructor(gl, volume, texture) {
    this.gl = gl;
    this.volume = volume;
    this.texture = texture;
    this.prog = compile(gl, CELL_TRIANGLES_VS, CAPTURE_FS, ['vPos', 'vNormal']);
    this.caseEdges = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D, this.caseEdges);
    gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.R8UI, 16, 256, 0, gl.RED_INTEGER, gl.UNSIGNED_BYTE, caseTable.edges);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
    this.vao = gl.createVertexArray(); // no attributes: the vertices pull their cells from textures
    this.cellTex = gl.createTexture();
    this.codeTex = gl.createTexture();
    this.rows = 0; // rows the cell textures hold
    this.maxRows = gl.getParameter(gl.MAX_TEXTURE_SIZE);
    this.feedback = gl.createTransformFeedback();
  }

  /**
   * Make the triangles of `parts` at isovalue `iso` in `mesh` (its buffers 0 and 1, drawn as a
   * triangle list from then on).
   * @param {GpuMesh} mesh
   * @param {Array<{cells: Uint32Array, cases: Uint8Array, counts: ArrayLike<number>}>} parts  each
   *   extractCells' lists (cells counting this volume's samples), buckets of 1..5 triangles
   * @param {number} iso
   */
  fill(mesh, parts, iso) {
    const gl = this.gl;
    let cells = 0;
    let triangles = 0;
    for (const m of parts) {
      cells += m.cells.length;
      for (let t = 0; t < CELL_BUCKETS; t++) triangles += (t + 1) * m.counts[t];
    }
    // Each part from a row of its own: whole rows, then the rest of its last.
    const rows = parts.reduce((r, m) => r + Math.ceil(m.cells.length / CELL_ROW), 0);
    if (rows > this.maxRows) throw new RangeError(`${cells} cut cells are more than this GPU's textures hold`);
    if (rows > this.rows) {
      this.rows = Math.min(this.maxRows, Math.max(rows, Math.ceil(this.rows * 1.25), 1));
      for (const [tex, format] of [[this.cellTex, gl.R32UI], [this.codeTex, gl.R8UI]]) {
        gl.bindTexture(gl.TEXTURE_2D, tex);
        gl.texImage2D(gl.TEXTURE_2D, 0, format, CELL_ROW, this.rows, 0, gl.RED_INTEGER,
          format === gl.R32UI ? gl.UNSIGNED_INT : gl.UNSIGNED_BYTE, null);
        gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
        gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
      }
    }
    gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
    const draws = []; // [first cell, cells, triangles each]
    let row = 0;
    for (const m of parts) {
      const n = m.cells.length;
      const whole = Math.floor(n / CELL_ROW);
      for (const [tex, data, type] of [[this.cellTex, m.cells, gl.UNSIGNED_INT], [this.codeTex, m.cases, gl.UNSIGNED_BYTE]]) {
        gl.bindTexture(gl.TEXTURE_2D, tex);
        if (whole) gl.texSubImage2D(gl.TEXTURE_2D, 0, 0, row, CELL_ROW, whole, gl.RED_INTEGER, type, data, 0);
        if (n > whole * CELL_ROW) {
          gl.texSubImage2D(gl.TEXTURE_2D, 0, 0, row + whole, n - whole * CELL_ROW, 1, gl.RED_INTEGER, type, data, whole * CELL_ROW);
        }
      }
      let first = row * CELL_ROW;
      for (let t = 0; t < CELL_BUCKETS; t++) {
        if (m.counts[t] > 0) draws.push([first, m.counts[t], t + 1]);
        first += m.counts[t];
      }
      row += Math.ceil(n / CELL_ROW);
    }
    const [positions, normals] = mesh.triangleList(triangles);
    if (triangles === 0) return;
    const { program, u } = this.prog;
    gl.useProgram(program);
    bindVolumeUniforms(gl, u, this.texture, this.volume, iso);
    [[this.caseEdges, u.uCaseEdges], [this.cellTex, u.uCells], [this.codeTex, u.uCodes]].forEach(([tex, at], k) => {
      gl.activeTexture(gl.TEXTURE6 + k);
      gl.bindTexture(gl.TEXTURE_2D, tex);
      gl.uniform1i(at, 6 + k);
    });
    gl.bindVertexArray(this.vao);
    capture(gl, this.feedback, [positions, normals], () => {
      for (const [first, count, t] of draws) {
        gl.uniform1i(u.uFirst, first);
        gl.uniform1i(u.uTriangles, t);
        gl.drawArrays(gl.POINTS, 0, 3 * t * count);
      }
    });
    gl.bindVertexArray(null);
  }
}

const SCENE_VS = `#version 300 es
in vec3 aPos;
in vec3 aNormal;
in vec3 aColor;      // walls: indirect or total radiance for the current isovalue
in vec3 aAlbedo;
uniform mat4 uViewProj;
out vec3 vWorld;
out vec3 vNormal;
out vec3 vColor;
out vec3 vAlbedo;
void main() {
  vWorld = aPos;
  vNormal = aNormal;
  vColor = aColor;
  vAlbedo = aAlbedo;
  gl_Position = uViewProj * vec4(aPos, 1.0);
}`;

// uMode: 0 local (headlight), 1 grid, 2 hybrid. uKind: 0 surface, 1 wall, 2 light.
const SCENE_FS = `#version 300 es
precision highp float;
precision highp sampler3D;
${SHADE_GLSL}
${INDIRECT_GLSL}
${TONE_GLSL}
in vec3 vWorld;
in vec3 vNormal;
in vec3 vColor;
in vec3 vAlbedo;
uniform int uMode;
uniform int uKind;
uniform bool uSpecular;
uniform vec3 uEye;
uniform sampler3D uGridTotal;
uniform vec3 uAlbedo, uTrans;
uniform float uKs, uShin;
out vec4 outColor;
void main() {
  vec3 wo = normalize(uEye - vWorld);
  vec3 n = normalize(vNormal);
  vec3 nOut = n;                     // the mesh's own side, as the bake's normals
  if (uKind != 0) {
    if (dot(n, wo) < 0.0) discard;   // walls and light are seen from inside the box only
    if (uKind == 2) { outColor = uMode == 0 ? vec4(1.0) : (uToneHere ? display(uLe) : vec4(uLe, 1.0)); return; }
  } else if (dot(n, wo) < 0.0) {
    n = -n;                          // two-sided surface: shade the side we see
  }
  vec3 albedo = uKind == 0 ? uAlbedo : vAlbedo;
  vec3 trans = uKind == 0 ? uTrans : vec3(0.0);
  float ks = uSpecular && uKind == 0 ? uKs : 0.0;
  if (uMode == 0) {
    float c = max(dot(n, wo), 0.0);
    vec3 h = ks * pow(c, uShin) * vec3(1.0);
    outColor = vec4(pow(clamp(albedo * (0.15 + 0.85 * c) + h, 0.0, 1.0), vec3(1.0 / 2.2)), 1.0);
    return;
  }
  vec3 L;
  vec3 spec;
  if (uKind == 0) {
    vec3 tc = ((vWorld - uGridOrigin) / uGridSpacing + 0.5) / uGridDims;
    if (uMode == 1) {
      L = texture(uGridTotal, tc).rgb;
      if (ks > 0.0) areaLight(vWorld, n, wo, albedo, trans, ks, uShin, 1.0, spec); else spec = vec3(0.0);
    } else {
      L = indirectLight(vWorld, nOut) + areaLight(vWorld, n, wo, albedo, trans, ks, uShin, 1.0, spec);
    }
  } else {
    L = vColor;
    if (uMode == 2) L += areaLight(vWorld, n, wo, albedo, trans, 0.0, 1.0, 0.0, spec);
    spec = vec3(0.0);
  }
  outColor = uToneHere ? display(L + spec) : vec4(L + spec, 1.0);
}`;

// Full-screen passes over the accumulation targets (no attributes: a triangle from gl_VertexID).
const QUAD_VS = `#version 300 es
void main() {
  vec2 p = vec2(gl_VertexID == 1 ? 3.0 : -1.0, gl_VertexID == 2 ? 3.0 : -1.0);
  gl_Position = vec4(p, 0.0, 1.0);
}`;

// The running mean: prev + (frame - prev) * weight, weight 1/(frames so far).
const ACCUMULATE_FS = `#version 300 es
precision highp float;
uniform sampler2D uFrame, uPrev;
uniform float uWeight;
out vec4 outColor;
void main() {
  ivec2 p = ivec2(gl_FragCoord.xy);
  outColor = mix(texelFetch(uPrev, p, 0), texelFetch(uFrame, p, 0), uWeight);
}`;

// rgb: mean linear radiance times coverage a (radiance for grid/hybrid, display colour for local).
const PRESENT_FS = `#version 300 es
precision highp float;
${TONE_GLSL}
uniform sampler2D uAccum;
uniform bool uTone;
uniform vec3 uBackground;
out vec4 outColor;
void main() {
  vec4 a = texelFetch(uAccum, ivec2(gl_FragCoord.xy), 0);
  vec3 c = a.a > 0.0 ? a.rgb / a.a : vec3(0.0);
  vec3 d = uTone ? display(c).rgb : c;
  outColor = vec4(mix(uBackground, d, clamp(a.a, 0.0, 1.0)), 1.0);
}`;

const BACKGROUND = [0.06, 0.06, 0.07];

/** Radical inverse in base b: the Halton sequence for sub-pixel jitter. */
function halton(i, b) {
  let f = 1;
  let r = 0;
  for (; i > 0; i = Math.floor(i / b)) { f /= b; r += f * (i % b); }
  return r;
}

const SHADOW_VS = `#version 300 es
in vec3 aPos;
uniform vec3 uLightPos;
uniform int uAxis;
uniform float uSign, uNear, uFar;
out vec3 vD;
void main() {
  vec3 d = aPos - uLightPos;
  vD = d;
  float f, u, v;
  if (uAxis == 0) { f = d.x; u = d.y; v = d.z; }
  else if (uAxis == 1) { f = d.y; u = d.z; v = d.x; }
  else { f = d.z; u = d.x; v = d.y; }
  f *= uSign;
  gl_Position = vec4(u, v, f * (uFar + uNear) / (uFar - uNear) - 2.0 * uFar * uNear / (uFar - uNear), f);
}`;

const SHADOW_FS = `#version 300 es
precision highp float;
in vec3 vD;
uniform float uFar;
void main() { gl_FragDepth = length(vD) / uFar; }`;

// Direct light at arbitrary points, one per pixel of a float target (for readDirectAt).
const PROBE_VS = `#version 300 es
in vec3 aPos;
in vec3 aNormal;
uniform vec2 uTarget;  // target width, height in pixels
out vec3 vWorld;
out vec3 vNormal;
void main() {
  float i = float(gl_VertexID);
  float x = mod(i, uTarget.x), y = floor(i / uTarget.x);
  gl_Position = vec4((x + 0.5) / uTarget.x * 2.0 - 1.0, (y + 0.5) / uTarget.y * 2.0 - 1.0, 0.0, 1.0);
  gl_PointSize = 1.0;
  vWorld = aPos;
  vNormal = aNormal;
}`;

// The hybrid view's indirect light at arbitrary points (for readIndirectAt).
const INDIRECT_PROBE_FS = `#version 300 es
precision highp float;
${INDIRECT_GLSL}
in vec3 vWorld;
in vec3 vNormal;
out vec4 outColor;
void main() { outColor = vec4(indirectLight(vWorld, normalize(vNormal)), 1.0); }`;

const PROBE_FS = `#version 300 es
precision highp float;
${SHADE_GLSL}
in vec3 vWorld;
in vec3 vNormal;
uniform vec3 uAlbedo, uTrans;
uniform float uAcne;
out vec4 outColor;
void main() {
  vec3 spec;
  outColor = vec4(areaLight(vWorld, normalize(vNormal), vec3(0.0, 0.0, 1.0), uAlbedo, uTrans, 0.0, 1.0, uAcne, spec), 1.0);
}`;

/** A linked program of `vs` and `fs` and its uniforms' locations; `varyings` are captured by
 * transform feedback where given, each into a buffer of its own. */
function compile(gl, vs, fs, varyings) {
  const make = (type, src) => {
    const s = gl.createShader(type);
    gl.shaderSource(s, src);
    gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(`shader: ${gl.getShaderInfoLog(s)}`);
    return s;
  };
  const p = gl.createProgram();
  gl.attachShader(p, make(gl.VERTEX_SHADER, vs));
  gl.attachShader(p, make(gl.FRAGMENT_SHADER, fs));
  gl.bindAttribLocation(p, 0, 'aPos');
  gl.bindAttribLocation(p, 1, 'aNormal');
  gl.bindAttribLocation(p, 2, 'aColor');
  gl.bindAttribLocation(p, 3, 'aAlbedo');
  if (varyings) gl.transformFeedbackVaryings(p, varyings, gl.SEPARATE_ATTRIBS);
  gl.linkProgram(p);
  if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error(`program: ${gl.getProgramInfoLog(p)}`);
  const n = gl.getProgramParameter(p, gl.ACTIVE_UNIFORMS);
  const u = {};
  for (let i = 0; i < n; i++) {
    const name = gl.getActiveUniform(p, i).name.replace(/\[0\]$/, '');
    u[name] = gl.getUniformLocation(p, name);
  }
  return { program: p, u };
}

/** A mesh in GPU buffers: attributes 0 position, 1 normal, 2 colour, 3 albedo; Uint32 indices. */
export class GpuMesh {
  constructor(gl) {
    this.gl = gl;
    this.vao = gl.createVertexArray();
    this.buffers = [];
    this.ibo = gl.createBuffer();
    this.count = 0;
  }
  attribute(slot, data, usage) {
    const gl = this.gl;
    gl.bindVertexArray(this.vao);
    if (!this.buffers[slot]) this.buffers[slot] = gl.createBuffer();
    gl.bindBuffer(gl.ARRAY_BUFFER, this.buffers[slot]);
    gl.bufferData(gl.ARRAY_BUFFER, data, usage ?? gl.STATIC_DRAW);
    gl.enableVertexAttribArray(slot);
    gl.vertexAttribPointer(slot, 3, gl.FLOAT, false, 0, 0);
    gl.bindVertexArray(null);
  }
  indices(data) {
    const gl = this.gl;
    gl.bindVertexArray(this.vao);
    gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, this.ibo);
    gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, data, gl.STATIC_DRAW);
    gl.bindVertexArray(null);
    this.count = data.length;
  }
  /**
   * A mesh in parts, each part's indices counting its own vertices (as slab workers send them):
   * positions and normals (attributes 0, 1) and indices. All parts go into one buffer per
   * attribute with bufferSubData (no merge copy; the buffers are reused while the mesh fits),
   * and each part is drawn with its attributes offset to its first vertex.
   */
  setParts(parts) {
    const gl = this.gl;
    this.listCount = 0;
    const attributes = [[0, 'positions', 3], [1, 'normals', 3]];
    let nv = 0;
    let ni = 0;
    for (const m of parts) {
      nv += m.vertexCount ?? m.positions.length / 3;
      ni += m.indices.length;
    }
    const cap = this.partCapacity || (this.partCapacity = { i: 0 }); // bytes, per buffer slot
    gl.bindVertexArray(null);
    for (const [slot, , size] of attributes) {
      if (!this.buffers[slot]) this.buffers[slot] = gl.createBuffer();
      if (4 * size * nv > (cap[slot] ?? 0)) {
        cap[slot] = Math.ceil(4 * size * nv * 1.25);
        gl.bindBuffer(gl.ARRAY_BUFFER, this.buffers[slot]);
        gl.bufferData(gl.ARRAY_BUFFER, cap[slot], gl.STATIC_DRAW);
      }
    }
    gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, this.ibo);
    if (4 * ni > cap.i) {
      cap.i = Math.ceil(4 * ni * 1.25);
      gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, cap.i, gl.STATIC_DRAW);
    }
    this.vaos = this.vaos || [];
    this.draws = [];
    let v0 = 0;
    let i0 = 0;
    parts.forEach((m, p) => {
      gl.bufferSubData(gl.ELEMENT_ARRAY_BUFFER, 4 * i0, m.indices);
      if (!this.vaos[p]) this.vaos[p] = gl.createVertexArray();
      gl.bindVertexArray(this.vaos[p]);
      gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, this.ibo);
      for (const [slot, name, size] of attributes) {
        gl.bindBuffer(gl.ARRAY_BUFFER, this.buffers[slot]);
        gl.bufferSubData(gl.ARRAY_BUFFER, 4 * size * v0, m[name]);
        gl.enableVertexAttribArray(slot);
        gl.vertexAttribPointer(slot, size, gl.FLOAT, false, 0, 4 * size * v0);
      }
      gl.bindVertexArray(null);
      gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, this.ibo);
      this.draws.push([this.vaos[p], m.indices.length, 4 * i0]);
      v0 += m.vertexCount ?? m.positions.length / 3;
      i0 += m.indices.length;
    });
    this.count = ni;
  }
  /**
   * Make this a non-indexed triangle list of `triangles` triangles, its positions and normals
   * (attributes 0, 1) to be written by the GPU (CellTriangles); returns those two buffers.
   */
  triangleList(triangles) {
    const gl = this.gl;
    const bytes = 36 * triangles;
    const cap = this.partCapacity || (this.partCapacity = { i: 0 });
    for (const slot of [0, 1]) {
      if (!this.buffers[slot]) this.buffers[slot] = gl.createBuffer();
      if (bytes > (cap[slot] ?? 0)) {
        cap[slot] = Math.ceil(bytes * 1.25);
        gl.bindBuffer(gl.ARRAY_BUFFER, this.buffers[slot]);
        gl.bufferData(gl.ARRAY_BUFFER, cap[slot], gl.DYNAMIC_COPY);
      }
    }
    if (!this.listVao) {
      this.listVao = gl.createVertexArray();
      gl.bindVertexArray(this.listVao);
      for (const slot of [0, 1]) {
        gl.bindBuffer(gl.ARRAY_BUFFER, this.buffers[slot]);
        gl.enableVertexAttribArray(slot);
        gl.vertexAttribPointer(slot, 3, gl.FLOAT, false, 0, 0);
      }
      gl.bindVertexArray(null);
    }
    gl.bindBuffer(gl.ARRAY_BUFFER, null);
    this.listCount = 3 * triangles;
    this.count = 0;
    this.draws = [];
    return [this.buffers[0], this.buffers[1]];
  }

  /** A triangle list's positions and normals read back from the GPU (n*9 floats each). */
  readTriangleList() {
    const [positions, normals] = [0, 1].map((slot) => readFloats(this.gl, this.buffers[slot], 3 * (this.listCount || 0)));
    return { positions, normals };
  }

  draw() {
    const gl = this.gl;
    if (this.listCount) {
      gl.bindVertexArray(this.listVao);
      gl.drawArrays(gl.TRIANGLES, 0, this.listCount);
      gl.bindVertexArray(null);
      return;
    }
    if (!this.count) return;
    for (const [vao, count, offset] of this.draws || [[this.vao, this.count, 0]]) {
      if (!count) continue;
      gl.bindVertexArray(vao);
      gl.drawElements(gl.TRIANGLES, count, gl.UNSIGNED_INT, offset);
    }
    gl.bindVertexArray(null);
  }
}

/**
 * Owns the GL context and everything drawn in it.
 *
 * @param {HTMLCanvasElement} canvas
 * @param {object} data    the loaded job (see loader.interpretGridFile)
 * @param {object} scene   readScene() output
 * @param {(k: number) => number[][]} lightSet  the k-th set of world xyz points on the light (at
 *   most MAX_LIGHT_POINTS, stratified; a fresh jitter for every k)
 * @param {{shadowSize?: number, maxFrames?: number}} [options]  shadow face size in texels; how
 *   many light sets a resting view averages before it stops refining
 * @throws {WebGLUnavailableError} when WebGL2 is missing
 */
export class Renderer {
  constructor(canvas, data, scene, lightSet, { shadowSize = 256, maxFrames = 32 } = {}) {
    const gl = canvas.getContext('webgl2', { antialias: true, preserveDrawingBuffer: false });
    if (!gl) throw new WebGLUnavailableError('This browser has no WebGL2, which the viewer needs.');
    this.canvas = canvas;
    this.gl = gl;
    this.scene = scene;
    this.data = data;
    this.lightSet = (k) => lightSet(k).slice(0, MAX_LIGHT_POINTS);
    this.setIndex = 0;
    this.lightPoints = this.lightSet(0);
    this.shadowSize = shadowSize;
    this.pointsReady = 0;
    this.maxFrames = maxFrames;
    this.frames = 0;          // light sets averaged into the accumulation target
    this.accumKey = null;     // what the average was taken of (camera, size, settings)
    this.version = 0;         // bumped when the walls' colours change
    this.floatTargets = !!gl.getExtension('EXT_color_buffer_float');

    this.sceneProg = compile(gl, SCENE_VS, SCENE_FS);
    this.shadowProg = compile(gl, SHADOW_VS, SHADOW_FS);
    /** The volume as an R32F 3D texture, for surfaces as cut cells; null where it does not fit. */
    this.volumeTex = volumeTexture(gl, data.volume);
    /** Whether this renderer takes surfaces as cut cells (the GPU makes their triangles from the
     * volume texture). */
    this.gpuVertices = !!this.volumeTex;
    /** The renderer's name, and whether it rasterises on the CPU (SwiftShader, llvmpipe, ...). */
    this.gpuName = rendererName(gl);
    this.softwareGpu = SOFTWARE_RENDERERS.test(this.gpuName);
    if (this.volumeTex) {
      this.cellTriangles = new CellTriangles(gl, data.volume, this.volumeTex);
    }
    this.probeProg = compile(gl, PROBE_VS, PROBE_FS);
    this.indirectProbeProg = compile(gl, PROBE_VS, INDIRECT_PROBE_FS);
    if (this.floatTargets) {
      this.accumulateProg = compile(gl, QUAD_VS, ACCUMULATE_FS);
      this.presentProg = compile(gl, QUAD_VS, PRESENT_FS);
      this.quadVao = gl.createVertexArray();
    }

    this.gridTotal = this.#gridTexture(data.grid.total);
    this.gridIndirect = this.#gridTexture(data.grid.indirect);
    this.levelTex = this.#levelTextures(data.levels);   // one per slot, or null
    this.levelSlots = [-1, -1];      // the baked level whose cubes each slot holds
    this.levelWeight = [0, 0];       // and its weight at the current isovalue
    this.levelBracket = null;
    this.levelUploads = 0;           // levels uploaded so far (a new bracket pair uploads what it lacks)

    this.shadowTex = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D_ARRAY, this.shadowTex);
    gl.texStorage3D(gl.TEXTURE_2D_ARRAY, 1, gl.DEPTH_COMPONENT32F, shadowSize, shadowSize, MAX_LIGHT_POINTS * 6);
    gl.texParameteri(gl.TEXTURE_2D_ARRAY, gl.TEXTURE_MIN_FILTER, gl.LINEAR);
    gl.texParameteri(gl.TEXTURE_2D_ARRAY, gl.TEXTURE_MAG_FILTER, gl.LINEAR);
    gl.texParameteri(gl.TEXTURE_2D_ARRAY, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
    gl.texParameteri(gl.TEXTURE_2D_ARRAY, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
    gl.texParameteri(gl.TEXTURE_2D_ARRAY, gl.TEXTURE_COMPARE_MODE, gl.COMPARE_REF_TO_TEXTURE);
    gl.texParameteri(gl.TEXTURE_2D_ARRAY, gl.TEXTURE_COMPARE_FUNC, gl.LEQUAL);
    this.shadowFbo = gl.createFramebuffer();
    this.targets = null;

    this.surface = new GpuMesh(gl);
    this.walls = new GpuMesh(gl);
    this.light = new GpuMesh(gl);
    this.#buildWalls();
    this.#buildLight();

    const { lo, hi } = this.bounds();
    this.shadowFar = 2 * length(sub(hi, lo));
    this.shadowNear = 1e-3 * this.shadowFar;
    this.settings = { mode: 'hybrid', specular: true, walls: true, exposure: 1 };
  }

  #gridTexture(rgbaHalf) {
    const gl = this.gl;
    const [W, H, D] = this.data.grid.dims;
    const t = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_3D, t);
    gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
    gl.texImage3D(gl.TEXTURE_3D, 0, gl.RGBA16F, W, H, D, 0, gl.RGBA, gl.HALF_FLOAT, rgbaHalf);
    gl.texParameteri(gl.TEXTURE_3D, gl.TEXTURE_MIN_FILTER, gl.LINEAR);
    gl.texParameteri(gl.TEXTURE_3D, gl.TEXTURE_MAG_FILTER, gl.LINEAR);
    for (const w of [gl.TEXTURE_WRAP_S, gl.TEXTURE_WRAP_T, gl.TEXTURE_WRAP_R]) gl.texParameteri(gl.TEXTURE_3D, w, gl.CLAMP_TO_EDGE);
    return t;
  }

  /** The 3D textures of the two slots of ambient cubes (see INDIRECT_GLSL), or null without cubes. */
  #levelTextures(levels) {
    const gl = this.gl;
    if (!levels) return null;
    const [w, h, d] = levels.dims;
    const depth = 6 * (d + 2);
    const max = gl.getParameter(gl.MAX_3D_TEXTURE_SIZE);
    if (Math.max(w, h, depth) > max) {
      console.warn(`ambient cubes need a ${w}x${h}x${depth} texture, over this GPU's ${max}: hybrid uses the grid's indirect light`);
      return null;
    }
    return [0, 1].map(() => {
      const t = gl.createTexture();
      gl.bindTexture(gl.TEXTURE_3D, t);
      gl.texStorage3D(gl.TEXTURE_3D, 1, gl.RGB16F, w, h, depth);
      gl.texParameteri(gl.TEXTURE_3D, gl.TEXTURE_MIN_FILTER, gl.LINEAR);
      gl.texParameteri(gl.TEXTURE_3D, gl.TEXTURE_MAG_FILTER, gl.LINEAR);
      for (const a of [gl.TEXTURE_WRAP_S, gl.TEXTURE_WRAP_T, gl.TEXTURE_WRAP_R]) gl.texParameteri(gl.TEXTURE_3D, a, gl.CLAMP_TO_EDGE);
      return t;
    });
  }

  /** Upload level `l`'s six bins into slot `slot`, each slab with its edge slices repeated. */
  #uploadLevel(l, slot) {
    const gl = this.gl;
    const { dims: [w, h, d], data } = this.data.levels;
    const slice = w * h * 3;
    gl.bindTexture(gl.TEXTURE_3D, this.levelTex[slot]);
    gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
    for (let b = 0; b < 6; b++) {
      const z0 = b * (d + 2);
      const src = (l * 6 + b) * d * slice;
      gl.texSubImage3D(gl.TEXTURE_3D, 0, 0, 0, z0, w, h, 1, gl.RGB, gl.HALF_FLOAT, data, src);
      gl.texSubImage3D(gl.TEXTURE_3D, 0, 0, 0, z0 + 1, w, h, d, gl.RGB, gl.HALF_FLOAT, data, src);
      gl.texSubImage3D(gl.TEXTURE_3D, 0, 0, 0, z0 + d + 1, w, h, 1, gl.RGB, gl.HALF_FLOAT, data, src + (d - 1) * slice);
    }
    this.levelSlots[slot] = l;
    this.levelUploads++;
  }

  /**
   * The isovalue of the drawn surface, for its indirect light from the ambient cubes: the two
   * baked levels that bracket it (bracketLevels) go into the texture's slots, a level already in
   * one staying where it is, so only a new bracket pair uploads anything.
   */
  setLevelIsovalue(iso) {
    const levels = this.data.levels;
    if (!this.levelTex) return;
    const br = bracketLevels(this.data.isovalues, levels.samples, iso);
    if (!br) return;
    const need = br.t === 0 || br.lo === br.hi ? [[br.lo, 1]] : [[br.lo, 1 - br.t], [br.hi, br.t]];
    const free = [0, 1].filter((s) => !need.some(([l]) => this.levelSlots[s] === l));
    const weight = [0, 0];
    const t0 = performance.now();
    for (const [l, w] of need) {
      let slot = this.levelSlots.indexOf(l);
      if (slot < 0) {
        this.#uploadLevel(l, slot = free.shift());
        this.levelUploadMs = performance.now() - t0;  // CPU side of the last bracket's uploads
      }
      weight[slot] = w;
    }
    if (weight[0] !== this.levelWeight[0] || weight[1] !== this.levelWeight[1]) this.version++;
    this.levelWeight = weight;
    this.levelBracket = { ...br, isovalue: iso };
  }

  /** Where the hybrid indirect light comes from now: the cubes' bracket, or the grid. */
  levelState() {
    if (!this.levelTex) return { source: 'grid', hasLevels: !!this.data.levels };
    return { source: 'levels', hasLevels: true, ...this.levelBracket, slots: [...this.levelSlots],
             weights: [...this.levelWeight], uploads: this.levelUploads, uploadMs: this.levelUploadMs ?? null };
  }

  #bindIndirectUniforms(u) {
    const gl = this.gl;
    const g = this.data.grid;
    gl.activeTexture(gl.TEXTURE2);
    gl.bindTexture(gl.TEXTURE_3D, this.gridIndirect);
    gl.uniform1i(u.uGridIndirect, 2);
    gl.uniform3fv(u.uGridOrigin, g.origin);
    gl.uniform3fv(u.uGridSpacing, g.spacing);
    gl.uniform3fv(u.uGridDims, g.dims);
    const has = !!this.levelTex && this.levelBracket !== null;
    gl.uniform1i(u.uHasLevels, has ? 1 : 0);
    [0, 1].forEach((slot) => {
      gl.activeTexture(gl.TEXTURE3 + slot);
      gl.bindTexture(gl.TEXTURE_3D, has ? this.levelTex[slot] : this.gridIndirect);  // a 3D texture either way
      gl.uniform1i(slot ? u.uLevels1 : u.uLevels0, 3 + slot);
    });
    if (has) {
      const lv = this.data.levels;
      gl.uniform3fv(u.uLevelOrigin, lv.origin);
      gl.uniform3fv(u.uLevelSpacing, lv.spacing);
      gl.uniform3fv(u.uLevelDims, lv.dims);
      gl.uniform2fv(u.uLevelWeight, this.levelWeight);
    }
  }

  /** Float colour targets at the canvas size: one frame (with depth) and two running means. */
  #ensureTargets() {
    const gl = this.gl;
    const { width, height } = this.canvas;
    if (this.targets && this.targets.width === width && this.targets.height === height) return this.targets;
    if (this.targets) {
      for (const t of this.targets.textures) gl.deleteTexture(t);
      for (const f of this.targets.fbos) gl.deleteFramebuffer(f);
      gl.deleteRenderbuffer(this.targets.depth);
    }
    const texture = (format) => {
      const t = gl.createTexture();
      gl.bindTexture(gl.TEXTURE_2D, t);
      gl.texStorage2D(gl.TEXTURE_2D, 1, format, width, height);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
      return t;
    };
    const textures = [texture(gl.RGBA16F), texture(gl.RGBA32F), texture(gl.RGBA32F)];
    const depth = gl.createRenderbuffer();
    gl.bindRenderbuffer(gl.RENDERBUFFER, depth);
    gl.renderbufferStorage(gl.RENDERBUFFER, gl.DEPTH_COMPONENT24, width, height);
    const fbos = textures.map((t, i) => {
      const f = gl.createFramebuffer();
      gl.bindFramebuffer(gl.FRAMEBUFFER, f);
      gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, t, 0);
      if (i === 0) gl.framebufferRenderbuffer(gl.FRAMEBUFFER, gl.DEPTH_ATTACHMENT, gl.RENDERBUFFER, depth);
      return f;
    });
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    this.targets = { width, height, textures, fbos, depth, current: 1 };
    this.frames = 0;
    return this.targets;
  }

  #buildWalls() {
    const w = this.data.walls;
    if (!w || !w.vertexCount) return;
    this.walls.attribute(0, w.positions);
    this.walls.attribute(1, w.normals);
    this.walls.attribute(3, w.albedo.length ? w.albedo : new Float32Array(w.vertexCount * 3).fill(0.7));
    this.walls.attribute(2, new Float32Array(w.vertexCount * 3), this.gl.DYNAMIC_DRAW);
    this.walls.indices(w.indices);
    this.wallColours = denoiseWalls(w);
  }

  #buildLight() {
    const L = this.scene.light;
    // Just inside the ceiling so it does not fight with the wall in depth.
    const c = add(L.corner, scale(L.normal, 1e-3 * length(L.edgeU)));
    const p = [c, add(c, L.edgeU), add(add(c, L.edgeU), L.edgeV), add(c, L.edgeV)].flat();
    this.light.attribute(0, new Float32Array(p));
    this.light.attribute(1, new Float32Array([0, 1, 2, 3].flatMap(() => L.normal)));
    this.light.indices(new Uint32Array([0, 1, 2, 0, 2, 3]));
  }

  /** World xyz box of everything drawn: the walls if any, else the volume. */
  bounds() {
    const w = this.data.walls;
    const lo = [Infinity, Infinity, Infinity];
    const hi = [-Infinity, -Infinity, -Infinity];
    if (w && w.vertexCount) {
      for (let i = 0; i < w.positions.length; i += 3) {
        for (let a = 0; a < 3; a++) {
          lo[a] = Math.min(lo[a], w.positions[i + a]);
          hi[a] = Math.max(hi[a], w.positions[i + a]);
        }
      }
      return { lo, hi };
    }
    const v = this.data.volume;
    return { lo: [...v.origin], hi: v.origin.map((o, a) => o + (v.dims[a] - 1) * v.spacing[a]) };
  }

  /** Replace the isosurface mesh (world xyz positions and normals, Uint32 triangle indices). */
  setSurface(positions, normals, indices) {
    this.setSurfaceParts([{ positions, normals, indices }]);
  }

  /**
   * Replace the isosurface mesh by parts, each indexing its own vertices: {positions, normals,
   * indices}, or where `gpuVertices` is true, as cut cells {cells, cases, counts} (mc.js's
   * extractCells, counting the samples of data.volume). `iso` is the isovalue they were
   * extracted at (the cells' triangles are made at it).
   */
  setSurfaceParts(parts, iso) {
    if (parts.some((m) => m.cells) && !this.volumeTex) throw new Error('cut cells need the volume texture (gpuVertices is false)');
    if (parts.length > 0 && parts.every((m) => m.cells)) this.cellTriangles.fill(this.surface, parts, iso);
    else this.surface.setParts(parts);
    // New shadows from the first light set again, and a new average.
    this.#useLightSet(0);
    this.frames = 0;
  }

  #useLightSet(k) {
    this.setIndex = k;
    this.lightPoints = this.lightSet(k);
    this.pointsReady = 0;
  }

  /** Wall radiance for isovalue `iso`: lerp between the two baked levels that bracket it. */
  setWallIsovalue(iso, isovalues) {
    const w = this.data.walls;
    if (!w || !w.vertexCount) return;
    const src = this.settings.mode === 'grid' ? this.wallColours.total : this.wallColours.indirect;
    const L = isovalues.length;
    let l = 0;
    let t = 0;
    if (L > 1) {
      while (l < L - 2 && iso > isovalues[l + 1]) l++;
      t = Math.min(Math.max((iso - isovalues[l]) / (isovalues[l + 1] - isovalues[l] || 1), 0), 1);
    }
    const n = w.vertexCount * 3;
    const a = src.subarray(l * n, (l + 1) * n);
    const b = L > 1 ? src.subarray((l + 1) * n, (l + 2) * n) : a;
    const out = new Float32Array(n);
    for (let i = 0; i < n; i++) out[i] = a[i] + t * (b[i] - a[i]);
    this.walls.attribute(2, out, this.gl.DYNAMIC_DRAW);
    this.wallIso = iso;
    this.version++;
  }

  /** Light points averaged into the shown image so far (the current set's ready points while the
   * first set is still being drawn). */
  samplesShown() {
    return this.frames ? this.frames * this.lightPoints.length : this.pointsReady;
  }

  /** True while a resting view still has work: shadows to draw or light sets to average. */
  refining() {
    if (!this.floatTargets) return this.pointsReady < this.lightPoints.length;
    return this.frames < this.maxFrames;
  }

  /** True once the shown image holds at least one whole light set. */
  complete() { return this.floatTargets ? this.frames > 0 : this.pointsReady >= this.lightPoints.length; }

  /** Draw the shadow faces of up to `count` more light points of the current set. */
  refineShadows(count) {
    const gl = this.gl;
    const end = Math.min(this.pointsReady + count, this.lightPoints.length);
    if (end <= this.pointsReady) return;
    const { program, u } = this.shadowProg;
    gl.useProgram(program);
    gl.bindFramebuffer(gl.FRAMEBUFFER, this.shadowFbo);
    gl.drawBuffers([gl.NONE]);
    gl.readBuffer(gl.NONE);
    gl.viewport(0, 0, this.shadowSize, this.shadowSize);
    gl.enable(gl.DEPTH_TEST);
    gl.disable(gl.CULL_FACE);
    gl.disable(gl.BLEND);
    gl.uniform1f(u.uNear, this.shadowNear);
    gl.uniform1f(u.uFar, this.shadowFar);
    for (let l = this.pointsReady; l < end; l++) {
      gl.uniform3fv(u.uLightPos, this.lightPoints[l]);
      for (let face = 0; face < 6; face++) {
        gl.framebufferTextureLayer(gl.FRAMEBUFFER, gl.DEPTH_ATTACHMENT, this.shadowTex, 0, l * 6 + face);
        gl.clearDepth(1);
        gl.clear(gl.DEPTH_BUFFER_BIT);
        gl.uniform1i(u.uAxis, face >> 1);
        gl.uniform1f(u.uSign, face & 1 ? -1 : 1);
        this.surface.draw();
      }
    }
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    this.pointsReady = end;
  }

  #bindLightUniforms(u) {
    const gl = this.gl;
    const L = this.scene.light;
    gl.activeTexture(gl.TEXTURE0);
    gl.bindTexture(gl.TEXTURE_2D_ARRAY, this.shadowTex);
    gl.uniform1i(u.uShadow, 0);
    gl.uniform1i(u.uLightCount, this.pointsReady);
    const pts = new Float32Array(MAX_LIGHT_POINTS * 3);
    pts.set(this.lightPoints.flat());
    gl.uniform3fv(u.uLightPts, pts);
    gl.uniform3fv(u.uLightN, L.normal);
    gl.uniform3fv(u.uLe, L.radiance);
    gl.uniform1f(u.uLightArea, L.area);
    gl.uniform1f(u.uShadowFar, this.shadowFar);
    gl.uniform1f(u.uShadowTexel, 2 / this.shadowSize);
  }

  /**
   * One frame of work: draw up to `pointsPerFrame` more shadow points, then, when the current
   * light set is whole (or nothing is averaged yet), shade a frame and fold it into the running
   * mean; show the mean. A camera, size or setting unlike the mean's restarts it.
   * @param {{eye, target, up, fovy}} camera
   * @param {number} [pointsPerFrame]  shadow points drawn per call (6 depth faces each)
   */
  step(camera, pointsPerFrame = 4) {
    this.lastCamera = camera;
    const key = JSON.stringify([camera, this.canvas.width, this.canvas.height, this.settings, this.version]);
    if (key !== this.accumKey) { this.accumKey = key; this.frames = 0; }
    if (!this.floatTargets) {
      this.refineShadows(pointsPerFrame);
      this.#shade(camera, null, [0, 0]);
      return;
    }
    const t = this.#ensureTargets();
    if (this.frames > 0 && this.pointsReady >= this.lightPoints.length && this.frames < this.maxFrames) {
      this.#useLightSet(this.setIndex + 1);  // fresh stratified points for the next frame
    }
    this.refineShadows(pointsPerFrame);
    const whole = this.pointsReady >= this.lightPoints.length;
    if (this.frames < this.maxFrames && (whole || this.frames === 0)) {
      // Sub-pixel jitter after the first frame: the mean antialiases edges as it converges.
      const j = this.frames ? [halton(this.frames, 2) - 0.5, halton(this.frames, 3) - 0.5] : [0, 0];
      this.#shade(camera, t.fbos[0], j);
      const next = 3 - t.current;
      const weight = whole ? 1 / (this.frames + 1) : 1;
      this.#fullScreen(this.accumulateProg, t.fbos[next], (gl, u) => {
        gl.activeTexture(gl.TEXTURE0);
        gl.bindTexture(gl.TEXTURE_2D, t.textures[0]);
        gl.uniform1i(u.uFrame, 0);
        gl.activeTexture(gl.TEXTURE1);
        gl.bindTexture(gl.TEXTURE_2D, t.textures[t.current]);
        gl.uniform1i(u.uPrev, 1);
        gl.uniform1f(u.uWeight, weight);
      });
      t.current = next;
      if (whole) this.frames++;
    }
    this.present();
  }

  /** Drop the running mean: the next step shades it anew. */
  restart() { this.frames = 0; }

  /** Wait for the GPU to finish what was sent (for timings). */
  finish() {
    const px = new Uint8Array(4);
    this.gl.readPixels(0, 0, 1, 1, this.gl.RGBA, this.gl.UNSIGNED_BYTE, px);  // stalls until done
  }

  /** Show the running mean on the canvas (cheap: one full-screen pass). */
  present() {
    if (!this.floatTargets) {
      if (this.lastCamera) this.#shade(this.lastCamera, null, [0, 0]);
      return;
    }
    if (!this.targets) return;
    const t = this.targets;
    this.#fullScreen(this.presentProg, null, (gl, u) => {
      gl.activeTexture(gl.TEXTURE0);
      gl.bindTexture(gl.TEXTURE_2D, t.textures[t.current]);
      gl.uniform1i(u.uAccum, 0);
      gl.uniform1i(u.uTone, this.settings.mode === 'local' ? 0 : 1);
      gl.uniform1f(u.uExposure, this.settings.exposure);
      gl.uniform3fv(u.uBackground, BACKGROUND);
    });
  }

  #fullScreen(prog, fbo, bind) {
    const gl = this.gl;
    gl.bindFramebuffer(gl.FRAMEBUFFER, fbo);
    gl.viewport(0, 0, this.canvas.width, this.canvas.height);
    gl.disable(gl.DEPTH_TEST);
    gl.disable(gl.BLEND);
    gl.useProgram(prog.program);
    bind(gl, prog.u);
    gl.bindVertexArray(this.quadVao);
    gl.drawArrays(gl.TRIANGLES, 0, 3);
    gl.bindVertexArray(null);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
  }

  /** Draw the scene once with the camera, into `fbo` (linear, coverage in alpha) or the canvas
   * (tone mapped) when fbo is null; `jitter` in pixels. */
  #shade(camera, fbo, jitter) {
    const gl = this.gl;
    const canvas = this.canvas;
    const { lo, hi } = this.bounds();
    const diag = length(sub(hi, lo));
    const dist = length(sub(camera.eye, camera.target));
    const near = Math.max(dist - 2 * diag, dist * 0.01, 1e-4 * diag);
    const far = dist + 2 * diag;
    const proj = perspective(camera.fovy, canvas.width / canvas.height, near, far);
    this.viewProj = multiply(proj, lookAt(camera.eye, camera.target, camera.up));
    const vp = this.viewProj.slice();
    const [jx, jy] = [2 * jitter[0] / canvas.width, 2 * jitter[1] / canvas.height];
    for (let c = 0; c < 4; c++) { vp[c * 4] += jx * vp[c * 4 + 3]; vp[c * 4 + 1] += jy * vp[c * 4 + 3]; }

    gl.bindFramebuffer(gl.FRAMEBUFFER, fbo);
    gl.viewport(0, 0, canvas.width, canvas.height);
    if (fbo) gl.clearColor(0, 0, 0, 0); else gl.clearColor(...BACKGROUND, 1);
    gl.clearDepth(1);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    gl.enable(gl.DEPTH_TEST);
    gl.disable(gl.CULL_FACE);
    gl.disable(gl.BLEND);

    const s = this.settings;
    const m = this.scene.material;
    const use = ({ program, u }) => {
      gl.useProgram(program);
      this.#bindLightUniforms(u);
      gl.activeTexture(gl.TEXTURE1);
      gl.bindTexture(gl.TEXTURE_3D, this.gridTotal);
      gl.uniform1i(u.uGridTotal, 1);
      this.#bindIndirectUniforms(u);
      gl.uniformMatrix4fv(u.uViewProj, false, vp);
      gl.uniform3fv(u.uEye, camera.eye);
      gl.uniform1i(u.uMode, { local: 0, grid: 1, hybrid: 2 }[s.mode]);
      gl.uniform1i(u.uSpecular, s.specular ? 1 : 0);
      gl.uniform1i(u.uToneHere, fbo ? 0 : 1);
      gl.uniform1f(u.uExposure, s.exposure);
      gl.uniform3fv(u.uAlbedo, m.albedo);
      gl.uniform3fv(u.uTrans, m.transmission);
      gl.uniform1f(u.uKs, m.specular);
      gl.uniform1f(u.uShin, m.shininess);
      return u;
    };

    const u = use(this.sceneProg);
    gl.uniform1i(u.uKind, 0);
    this.surface.draw();
    if (s.walls) {
      gl.uniform1i(u.uKind, 1);
      this.walls.draw();
      gl.uniform1i(u.uKind, 2);
      this.light.draw();
    }
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
  }

  /**
   * Live direct light (no specular) at world points: the mean over `sets` light sets of the
   * shaded area light with their shadows, as the resting view converges to.
   * @param {Float32Array} positions  n*3 world xyz
   * @param {Float32Array} normals    n*3 unit normals (the side to light)
   * @param {{albedo: number[], transmission: number[]}} material
   * @param {{sets?: number, onSurface?: boolean}} [options]  light sets averaged (MAX_LIGHT_POINTS
   *   points each; default as a resting view); whether the points lie on the isosurface (shadow
   *   lookups offset along the normal, as the view does there) or on a wall (no offset)
   * @returns {Float32Array} n*3 radiance, W/(sr m^2)
   */
  readDirectAt(positions, normals, material, { sets = this.maxFrames, onSurface = true } = {}) {
    // The shown set, if already averaged into the image, must not be averaged twice.
    const shownSet = this.setIndex + (this.frames > 0 && this.pointsReady >= this.lightPoints.length ? 1 : 0);
    const n = positions.length / 3;
    const sum = new Float64Array(n * 3);
    this.#probe(this.probeProg, positions, normals, sets, (gl, u, k) => {
      this.#useLightSet(k);
      this.refineShadows(this.lightPoints.length);
      gl.useProgram(this.probeProg.program);
      this.#bindLightUniforms(u);
      gl.uniform3fv(u.uAlbedo, material.albedo);
      gl.uniform3fv(u.uTrans, material.transmission);
      gl.uniform1f(u.uAcne, onSurface ? 1 : 0);
    }, (rgba) => {
      for (let i = 0; i < n; i++) for (let c = 0; c < 3; c++) sum[i * 3 + c] += rgba[i * 4 + c];
    });
    this.#useLightSet(shownSet);  // its shadows are redrawn by the next frames
    const out = new Float32Array(n * 3);
    for (let i = 0; i < n * 3; i++) out[i] = sum[i] / sets;
    return out;
  }

  /**
   * The hybrid view's indirect light at world points, as the surface's shader computes it: the
   * ambient cubes of the levels bracketing the drawn surface's isovalue (setLevelIsovalue), or the
   * grid's indirect part for a file without them.
   * @param {Float32Array} positions  n*3 world xyz
   * @param {Float32Array} normals    n*3 unit normals, out of the region f > iso
   * @returns {Float32Array} n*3 radiance, W/(sr m^2)
   */
  readIndirectAt(positions, normals) {
    const n = positions.length / 3;
    const out = new Float32Array(n * 3);
    this.#probe(this.indirectProbeProg, positions, normals, 1, (gl, u) => this.#bindIndirectUniforms(u), (rgba) => {
      for (let i = 0; i < n; i++) for (let c = 0; c < 3; c++) out[i * 3 + c] = rgba[i * 4 + c];
    });
    return out;
  }

  /** Shade world points (one per pixel of a float target) `passes` times with a PROBE_VS
   * program; `bind(gl, uniforms, pass)` sets it up (the program is in use), `take(rgba)` reads. */
  #probe(prog, positions, normals, passes, bind, take) {
    const gl = this.gl;
    if (!this.floatTargets) throw new WebGLUnavailableError('float render targets (EXT_color_buffer_float) are missing');
    const n = positions.length / 3;
    const width = Math.max(1, Math.min(n, 1024));
    const height = Math.max(1, Math.ceil(n / width));
    const tex = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D, tex);
    gl.texStorage2D(gl.TEXTURE_2D, 1, gl.RGBA32F, width, height);
    const fbo = gl.createFramebuffer();
    const mesh = new GpuMesh(gl);
    mesh.attribute(0, positions);
    mesh.attribute(1, normals);
    const rgba = new Float32Array(width * height * 4);
    for (let k = 0; k < passes; k++) {
      gl.useProgram(prog.program);
      bind(gl, prog.u, k);
      gl.bindFramebuffer(gl.FRAMEBUFFER, fbo);
      gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, tex, 0);
      gl.drawBuffers([gl.COLOR_ATTACHMENT0]);
      gl.viewport(0, 0, width, height);
      gl.clearBufferfv(gl.COLOR, 0, [0, 0, 0, 0]);
      gl.disable(gl.DEPTH_TEST);
      gl.disable(gl.BLEND);
      gl.useProgram(prog.program);
      gl.uniform2f(prog.u.uTarget, width, height);
      gl.bindVertexArray(mesh.vao);
      gl.drawArrays(gl.POINTS, 0, n);
      gl.bindVertexArray(null);
      gl.readPixels(0, 0, width, height, gl.RGBA, gl.FLOAT, rgba);
      take(rgba);
    }
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    gl.deleteFramebuffer(fbo);
    gl.deleteTexture(tex);
    for (const b of mesh.buffers) if (b) gl.deleteBuffer(b);
    gl.deleteBuffer(mesh.ibo);
    gl.deleteVertexArray(mesh.vao);
  }
}

/**
 * Orbit camera about a target in the scene's frame: starts at the open front of the box looking
 * along +depth, `up` the scene's up axis.
 */
export class OrbitCamera {
  constructor(bounds, up, depth) {
    this.up = up;
    this.forward0 = depth;
    this.right0 = cross(depth, up);
    this.bounds = bounds;
    this.fovy = (40 * Math.PI) / 180;
    this.reset();
  }
  reset() {
    const { lo, hi } = this.bounds;
    this.target = scale(add(lo, hi), 0.5);
    const size = sub(hi, lo);
    const radius = 0.5 * length(size);
    this.distance = (radius / Math.sin(this.fovy / 2)) * 0.95;
    this.azimuth = 0;
    this.elevation = 0.12;
  }
  /** Unit vector from the target toward the eye. */
  direction() {
    const ce = Math.cos(this.elevation);
    const back = scale(this.forward0, -ce * Math.cos(this.azimuth));
    const side = scale(this.right0, ce * Math.sin(this.azimuth));
    return normalize(add(add(back, side), scale(this.up, Math.sin(this.elevation))));
  }
  get eye() { return add(this.target, scale(this.direction(), this.distance)); }
  basis() {
    const f = scale(this.direction(), -1);
    const r = normalize(cross(f, this.up));
    return { forward: f, right: r, up: cross(r, f) };
  }
  orbit(dAzimuth, dElevation) {
    this.azimuth += dAzimuth;
    this.elevation = Math.min(Math.max(this.elevation + dElevation, -1.5), 1.5);
  }
  zoom(factor) { this.distance *= factor; }
  pan(dx, dy) {
    const { right, up } = this.basis();
    const s = this.distance * Math.tan(this.fovy / 2) * 2;
    this.target = add(this.target, add(scale(right, -dx * s), scale(up, dy * s)));
  }
  view() { return { eye: this.eye, target: this.target, up: this.basis().up, fovy: this.fovy }; }
}

