// GLSL shared by the passes that shade: the area light with its shadow maps (SHADE_GLSL), the
// hybrid view's indirect light (INDIRECT_GLSL) and the tone curve (TONE_GLSL). Radiance in
// W/(sr m^2), positions world xyz.

/** Light points per light set: the shadow maps hold six depth faces for each. */
export const MAX_LIGHT_POINTS = 16;
/** Guards of shadow lookups on the isosurface against acne, in texels of a shadow face at the
 * point's distance: normal offset, depth bias, depth bias per unit slope (tan of the angle between
 * normal and light), and the largest slope used. */
export const ACNE = { normal: 0.25, bias: 1.0, slope: 1.0, maxSlope: 6.0 };

export const SHADE_GLSL = `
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
export const INDIRECT_GLSL = `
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

export const TONE_GLSL = `
uniform float uExposure;
uniform bool uToneHere;   // tone map in this pass (no accumulation target) or leave linear
vec3 aces(vec3 x) {
  return clamp((x * (2.51 * x + 0.03)) / (x * (2.43 * x + 0.59) + 0.14), 0.0, 1.0);
}
vec4 display(vec3 L) {
  return vec4(pow(aces(L * uExposure), vec3(1.0 / 2.2)), 1.0);
}
`;
