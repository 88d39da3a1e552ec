// The renderer's programs: the scene (surface, walls, light), the shadow faces, the full-screen
// passes of the running mean, and the probes that shade arbitrary points for readDirectAt and
// readIndirectAt.

import { INDIRECT_GLSL, SHADE_GLSL, TONE_GLSL } from './shade.glsl.js';

export const SCENE_VS = `#version 300 es
in vec3 aPos;
in vec3 aNormal;
in vec3 aColor;      // walls: indirect or total radiance for the current isovalue
in vec3 aAlbedo;
in vec4 aRest;       // the at-rest estimate's sum of indirect radiance (web/light/rest.js)
uniform mat4 uViewProj;
out vec3 vWorld;
out vec3 vNormal;
out vec3 vColor;
out vec3 vAlbedo;
out vec3 vRest;
void main() {
  vWorld = aPos;
  vNormal = aNormal;
  vColor = aColor;
  vAlbedo = aAlbedo;
  vRest = aRest.rgb;
  gl_Position = uViewProj * vec4(aPos, 1.0);
}`;

// uMode: 0 local (headlight), 1 grid, 2 hybrid. uKind: 0 surface, 1 wall, 2 light.
export const SCENE_FS = `#version 300 es
precision highp float;
precision highp sampler3D;
${SHADE_GLSL}
${INDIRECT_GLSL}
${TONE_GLSL}
in vec3 vWorld;
in vec3 vNormal;
in vec3 vColor;
in vec3 vAlbedo;
in vec3 vRest;
uniform bool uRest;          // hybrid at rest: the traced indirect light, vRest * uRestScale
uniform float uRestScale;
uniform int uMode;
uniform int uKind;
uniform bool uSpecular;
uniform vec3 uEye;
uniform sampler3D uGridTotal;
uniform vec3 uAlbedo, uTrans;
uniform float uKs, uShin;
uniform float uSolidSign;            // -1: the object is below the isovalue, its normals +grad f
out vec4 outColor;
void main() {
  vec3 wo = normalize(uEye - vWorld);
  vec3 n = normalize(vNormal) * (uKind == 0 ? uSolidSign : 1.0);
  vec3 nOut = n;                     // out of the object, as the bake's normals
  bool inner = false;                // the surface seen from its inner side (through an opening)
  if (uKind != 0) {
    if (dot(n, wo) < 0.0) discard;   // walls and light are seen from inside the box only
    if (uKind == 2) { outColor = uMode == 0 ? vec4(1.0) : (uToneHere ? display(uLe) : vec4(uLe, 1.0)); return; }
  } else {
    // Which side we see: the face's own normal turned to the eye against the outward normal, so
    // the winding does not matter and front faces at a silhouette (n a little away from the eye)
    // stay outer.
    vec3 ng = cross(dFdx(vWorld), dFdy(vWorld));
    if (dot(ng, wo) < 0.0) ng = -ng;
    inner = dot(ng, n) < 0.0;
    if (inner) n = -n;               // two-sided surface: shade the side we see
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
    // The bake samples the outer side only; the inner side of an open surface gets light only
    // through the surface's openings, so it takes none of the outer side's baked light: the live
    // direct light alone in hybrid mode, nothing in grid mode (docs/accuracy.md, "Image-space").
    if (uMode == 1) {
      L = inner ? vec3(0.0) : texture(uGridTotal, tc).rgb;
      if (ks > 0.0) areaLight(vWorld, n, wo, albedo, trans, ks, uShin, 1.0, spec); else spec = vec3(0.0);
    } else {
      vec3 indirect = uRest ? vRest * uRestScale : indirectLight(vWorld, nOut);
      L = (inner ? vec3(0.0) : indirect) + areaLight(vWorld, n, wo, albedo, trans, ks, uShin, 1.0, spec);
    }
  } else {
    L = uRest && uMode == 2 ? vRest * uRestScale : vColor;
    if (uMode == 2) L += areaLight(vWorld, n, wo, albedo, trans, 0.0, 1.0, 0.0, spec);
    spec = vec3(0.0);
  }
  outColor = uToneHere ? display(L + spec) : vec4(L + spec, 1.0);
}`;

// Full-screen passes over the accumulation targets (no attributes: a triangle from gl_VertexID).
export const QUAD_VS = `#version 300 es
void main() {
  vec2 p = vec2(gl_VertexID == 1 ? 3.0 : -1.0, gl_VertexID == 2 ? 3.0 : -1.0);
  gl_Position = vec4(p, 0.0, 1.0);
}`;

// The running mean: prev + (frame - prev) * weight, weight 1/(frames so far).
export const ACCUMULATE_FS = `#version 300 es
precision highp float;
uniform sampler2D uFrame, uPrev;
uniform float uWeight;
out vec4 outColor;
void main() {
  ivec2 p = ivec2(gl_FragCoord.xy);
  outColor = mix(texelFetch(uPrev, p, 0), texelFetch(uFrame, p, 0), uWeight);
}`;

// rgb: mean linear radiance times coverage a (radiance for grid/hybrid, display colour for local).
export const PRESENT_FS = `#version 300 es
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

export const SHADOW_VS = `#version 300 es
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

export const SHADOW_FS = `#version 300 es
precision highp float;
in vec3 vD;
uniform float uFar;
void main() { gl_FragDepth = length(vD) / uFar; }`;

// Direct light at arbitrary points, one per pixel of a float target (for readDirectAt).
export const PROBE_VS = `#version 300 es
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
export const INDIRECT_PROBE_FS = `#version 300 es
precision highp float;
${INDIRECT_GLSL}
in vec3 vWorld;
in vec3 vNormal;
out vec4 outColor;
void main() { outColor = vec4(indirectLight(vWorld, normalize(vNormal)), 1.0); }`;

export const PROBE_FS = `#version 300 es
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
