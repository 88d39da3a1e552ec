// The ray query against the extracted mesh's BVH (web/light/bvh.js), shared by the at-rest path
// tracer (rest.glsl.js) and the shading passes' traced visibility (shade.glsl.js). World xyz.

import { MAX_DEPTH, TEXTURE_WIDTH } from './bvh.js';

/**
 * The ray query against the mesh's BVH (web/light/bvh.js's layout): `meshHit(o, d, tMax, anyHit)`, the
 * closest hit (or any hit) of the ray o + t d, 0 < t < tMax, as {t, tri, u, v}; tri in the BVH's
 * triangle order, -1 for none. Sets highp int and sampler2D precision (the indices pass 2^16).
 */
export const TRACE_GLSL = `
precision highp int;
precision highp sampler2D;
#define TW ${TEXTURE_WIDTH}
#define STACK ${MAX_DEPTH + 2}
uniform sampler2D uNodes, uCorners;
uniform int uTriangles, uNodeCount;
#define MAX_VISITS uNodeCount
vec4 fetch(sampler2D s, int i) { return texelFetch(s, ivec2(i % TW, i / TW), 0); }

bool boxHit(vec3 o, vec3 inv, vec3 lo, vec3 hi, float tMax) {
  vec3 ta = (lo - o) * inv, tb = (hi - o) * inv;
  vec3 mn = min(ta, tb), mx = max(ta, tb);
  return max(max(mn.x, mn.y), max(mn.z, 0.0)) <= min(min(mx.x, mx.y), min(mx.z, tMax));
}

// Moller-Trumbore against triangle i; t, u, v where 0 < t < tMax, else t = -1.
vec3 triangleHit(int i, vec3 o, vec3 d, float tMax) {
  vec3 p0 = fetch(uCorners, 3 * i).xyz;
  vec3 e1 = fetch(uCorners, 3 * i + 1).xyz - p0, e2 = fetch(uCorners, 3 * i + 2).xyz - p0;
  vec3 pv = cross(d, e2);
  float det = dot(e1, pv);
  if (det == 0.0) return vec3(-1.0);
  vec3 s = o - p0;
  float u = dot(s, pv) / det;
  if (u < 0.0 || u > 1.0) return vec3(-1.0);
  vec3 q = cross(s, e1);
  float v = dot(d, q) / det;
  if (v < 0.0 || u + v > 1.0) return vec3(-1.0);
  float t = dot(e2, q) / det;
  return t > 0.0 && t < tMax ? vec3(t, u, v) : vec3(-1.0);
}

// The closest object hit before tMax (tri -1 for none), or with anyHit the first found.
struct Hit { float t; int tri; float u, v; };
Hit meshHit(vec3 o, vec3 d, float tMax, bool anyHit) {
  Hit h = Hit(tMax, -1, 0.0, 0.0);
  if (uTriangles == 0) return h;
  vec3 inv = 1.0 / mix(d, vec3(1e-30), equal(d, vec3(0.0)));
  int stack[STACK];
  int sp = 1;
  stack[0] = 0;
  // Bounded (a node is visited at most once in a well-formed tree) and kept inside the stack.
  int visits = 0;
  while (sp > 0) {
    if (++visits > MAX_VISITS) break;
    int k = stack[--sp];
    vec4 a = fetch(uNodes, 2 * k), b = fetch(uNodes, 2 * k + 1);
    if (!boxHit(o, inv, a.xyz, b.xyz, h.t)) continue;
    if (b.w >= 0.0) {
      if (sp + 2 > STACK) break;
      int right = int(a.w);
      if (d[int(b.w)] < 0.0) { stack[sp++] = k + 1; stack[sp++] = right; }   // nearer child on top
      else { stack[sp++] = right; stack[sp++] = k + 1; }
      continue;
    }
    int first = int(a.w), end = int(a.w) - int(b.w);
    for (int i = first; i < end; i++) {
      vec3 r = triangleHit(i, o, d, h.t);
      if (r.x > 0.0) { h = Hit(r.x, i, r.y, r.z); if (anyHit) return h; }
    }
  }
  return h;
}
`;
