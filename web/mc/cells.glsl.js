// GLSL of the marching cubes on the GPU: the volume texture and vertices placed on cut edges
// (volumeGlsl), the triangles of cut cells into transform feedback (CELL_TRIANGLES_VS).

// The volume on the GPU: a 3D texture, texel (i, j, k) = sample (i, j, k) as stored (R32F for
// float32 samples, R16UI / R8UI for 16- and 8-bit ones: `integer`), read with texelFetch only
// (no filtering: exact samples), and isosurface vertices placed from it. Everything here is in the
// stored samples' units: uIso too (the page maps the isovalue by the volume's scale and offset,
// cells.js), and gradients, whose direction is all a normal keeps. A vertex on the edge from
// sample p0 along axis sits where the volume, linear along the edge, crosses uIso; its normal is
// mc.js's: central differences (one-sided at the border) at the edge's two samples, per world
// unit, interpolated to the vertex and negated (along -grad f; where the gradient vanishes, the
// edge's direction, against the side where f rises). World xyz.
export const volumeGlsl = (integer) => `
uniform highp ${integer ? 'usampler3D' : 'sampler3D'} uVolume;
uniform ivec3 uVolDims;
uniform vec3 uVolOrigin, uVolSpacing;
uniform float uIso;
float sampleAt(ivec3 p) { return float(texelFetch(uVolume, p, 0).r); }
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
// offsets are n's bits (tables.js's EDGE_OWNER). uCells: each cell's corner-0 sample; uCodes: its
// case code. `integer`: the volume texture holds 16- or 8-bit samples (volumeGlsl).
export const CELL_ROW = 2048;
export const cellTrianglesVs = (integer) => `#version 300 es
${volumeGlsl(integer)}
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

// Transform feedback only: nothing is rasterised.
export const CAPTURE_FS = `#version 300 es
precision highp float;
out vec4 outColor;
void main() { outColor = vec4(0.0); }`;
