// The at-rest path tracer (web/light/rest.js): per pass one path per start on the surface and
// uWallPaths per start on the walls (their mean is the pass's sample there), K bounces with
// next-event estimation at every hit, the baked light read where a path ends; the mesh's BVH
// (web/light/bvh.js) in float textures, walls and light as analytic quads.
// Radiance in W/(sr m^2), positions world xyz. The same estimator as worker/ruler/rest.py.

import { MAX_DEPTH, TEXTURE_WIDTH } from './bvh.js';
import { INDIRECT_GLSL } from './shade.glsl.js';

/** Bounces a path makes at most (the shader's loop bound). */
export const MAX_BOUNCES = 16;
/** Paths a wall start traces per pass at most (the shader's loop bound). */
export const MAX_WALL_PATHS = 64;

/**
 * The ray query against the mesh's BVH (web/light/bvh.js's layout): `meshHit(o, d, tMax, anyHit)`, the
 * closest hit (or any hit) of the ray o + t d, 0 < t < tMax, as {t, tri, u, v}; tri in the BVH's
 * triangle order, -1 for none. Needs precision highp and the uniforms it declares.
 */
export const TRACE_GLSL = `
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

export const REST_FS = `#version 300 es
precision highp float;
precision highp int;
precision highp sampler2D;
precision highp sampler3D;
#define PI 3.14159265
#define MAX_BOUNCES ${MAX_BOUNCES}
#define MAX_WALL_PATHS ${MAX_WALL_PATHS}
${INDIRECT_GLSL}
${TRACE_GLSL}
uniform sampler2D uStartPos;     // xyz, and w: -1 the object, k wall k
uniform sampler2D uStartNormal;  // unit normal, the side the start's light leaves on
uniform sampler2D uPrevSum, uPrevSq;
uniform sampler2D uNormals, uWallCache;
uniform int uStarts, uStartWidth, uPass, uBounces, uWallCells, uWallPaths;
uniform vec3 uObjectAlbedo;
uniform vec3 uWallCorner[5], uWallU[5], uWallV[5], uWallN[5], uWallAlbedo[5];
uniform vec3 uLightCorner, uLightU, uLightV, uLightN, uLe;
uniform float uLightArea, uEps;
layout(location = 0) out vec4 outSum;
layout(location = 1) out vec4 outSq;

// PCG hash (Jarzynski and Olano 2020); a number per (start, pass, bounce, dimension).
uint pcg(uint v) {
  uint state = v * 747796405u + 2891336453u;
  uint word = ((state >> ((state >> 28u) + 4u)) ^ state) * 277803737u;
  return (word >> 22u) ^ word;
}
uint gStart, gPass;
float random(int bounce, int dim) {
  uint h = pcg(gStart + pcg(gPass + pcg(uint(bounce * 8 + dim))));
  return float(h >> 8) * (1.0 / 16777216.0);
}

// Cosine-weighted around unit n: n plus a uniform point on the unit sphere, normalised.
vec3 cosineDirection(vec3 n, float u1, float u2) {
  float z = 1.0 - 2.0 * u1;
  float r = sqrt(max(0.0, 1.0 - z * z));
  float phi = 2.0 * PI * u2;
  vec3 d = n + vec3(r * cos(phi), r * sin(phi), z);
  float l = length(d);
  return l < 1e-6 ? n : d / l;
}

// Ray against a quad seen from its normal's side: t in (0, tMax) and its (s, t) in [0, 1]^2.
vec3 quadHit(vec3 o, vec3 d, vec3 c, vec3 u, vec3 v, vec3 n, float tMax) {
  float den = dot(d, n);
  if (den >= 0.0) return vec3(-1.0);
  float t = dot(c - o, n) / den;
  if (!(t > 0.0 && t < tMax)) return vec3(-1.0);
  vec3 p = o + t * d - c;
  vec2 st = vec2(dot(p, u) / dot(u, u), dot(p, v) / dot(v, v));
  const float slack = 1e-6;  // rays through the box's edges land on one of its walls
  if (any(lessThan(st, vec2(-slack))) || any(greaterThan(st, vec2(1.0 + slack)))) return vec3(-1.0);
  return vec3(t, clamp(st, 0.0, 1.0));
}

// The walls' baked indirect radiance at (s, t) of wall k, as worker/ruler/shade.py interpolate_walls:
// barycentric in the cell's triangle, cells split from (i, j) to (i + 1, j + 1).
vec3 wallCache(int k, vec2 st) {
  int r1 = uWallCells + 1;
  vec2 g = clamp(st * float(uWallCells), 0.0, float(uWallCells) - 1e-4);
  int i = int(floor(g.x)), j = int(floor(g.y));
  vec2 f = g - floor(g);
  int base = k * r1 * r1;
  vec3 a = fetch(uWallCache, base + i * r1 + j).rgb, b = fetch(uWallCache, base + (i + 1) * r1 + j).rgb;
  vec3 c = fetch(uWallCache, base + (i + 1) * r1 + j + 1).rgb, dd = fetch(uWallCache, base + i * r1 + j + 1).rgb;
  return f.y <= f.x ? a + f.x * (b - a) + f.y * (c - b) : a + f.y * (dd - a) + f.x * (c - dd);
}

// Le reflected once at y (unit normal n toward the path's origin, albedo rho): one uniform
// point on the light, a shadow ray against the object (walls never occlude inside the box).
vec3 directLight(vec3 y, vec3 n, vec3 rho, int bounce) {
  vec3 p = uLightCorner + random(bounce, 2) * uLightU + random(bounce, 3) * uLightV;
  vec3 wi = p - y;
  float d2 = dot(wi, wi);
  vec3 w = wi * inversesqrt(d2);
  float cosY = dot(n, w), cosLight = -dot(uLightN, w);
  if (cosY <= 0.0 || cosLight <= 0.0) return vec3(0.0);
  vec3 o = y + uEps * n;
  if (meshHit(o, p - o, ${(1 - 1e-5).toFixed(6)}, true).tri >= 0) return vec3(0.0);
  return rho / PI * uLe * (cosY * cosLight / d2 * uLightArea);
}

// One path from start x (unit normal n, albedo rho): K bounces, Ld at every hit, the cache at
// the K-th; its estimate of the indirect radiance leaving x.
vec3 tracePath(vec3 x, vec3 n, vec3 rho0) {
  vec3 beta = rho0;
  vec3 o = x + uEps * n;
  vec3 d = cosineDirection(n, random(0, 0), random(0, 1));
  vec3 L = vec3(0.0);
  for (int bounce = 1; bounce <= MAX_BOUNCES; bounce++) {
    if (bounce > uBounces) break;
    float tMax = 3.4e38;
    int wall = -1;
    vec2 st = vec2(0.0);
    for (int k = 0; k < 5; k++) {
      vec3 q = quadHit(o, d, uWallCorner[k], uWallU[k], uWallV[k], uWallN[k], tMax);
      if (q.x > 0.0) { tMax = q.x; wall = k; st = q.yz; }
    }
    // The light sits in a hole of the ceiling: a hit on it (or on its plane there) ends the path.
    vec3 ql = quadHit(o, d, uLightCorner, uLightU, uLightV, uLightN, tMax * (1.0 + 1e-5));
    Hit h = meshHit(o, d, ql.x > 0.0 ? ql.x : tMax, false);
    if (h.tri < 0 && (ql.x > 0.0 || wall < 0)) break;   // the light, or out through the open side
    vec3 y, ng, rho, cache;
    if (h.tri >= 0) {
      y = o + h.t * d;
      vec3 p0 = fetch(uCorners, 3 * h.tri).xyz;
      ng = normalize(cross(fetch(uCorners, 3 * h.tri + 1).xyz - p0, fetch(uCorners, 3 * h.tri + 2).xyz - p0));
      if (dot(ng, d) > 0.0) ng = -ng;
      rho = uObjectAlbedo;
      if (bounce == uBounces) {
        vec3 ns = normalize((1.0 - h.u - h.v) * fetch(uNormals, 3 * h.tri).xyz
                            + h.u * fetch(uNormals, 3 * h.tri + 1).xyz + h.v * fetch(uNormals, 3 * h.tri + 2).xyz);
        // The bake holds the outer side only (where the normals face the path's origin).
        cache = dot(ns, ng) > 0.0 ? indirectLight(y, ns) : vec3(0.0);
      }
    } else {
      y = o + tMax * d;
      ng = uWallN[wall];
      rho = uWallAlbedo[wall];
      if (bounce == uBounces) cache = wallCache(wall, st);
    }
    L += beta * directLight(y, ng, rho, bounce);
    if (bounce == uBounces) { L += beta * cache; break; }
    beta *= rho;
    o = y + uEps * ng;
    d = cosineDirection(ng, random(bounce, 0), random(bounce, 1));
  }
  return L;
}

void main() {
  ivec2 px = ivec2(gl_FragCoord.xy);
  int id = px.y * uStartWidth + px.x;
  vec4 prevSum = texelFetch(uPrevSum, px, 0), prevSq = texelFetch(uPrevSq, px, 0);
  if (id >= uStarts) { outSum = prevSum; outSq = prevSq; return; }
  gStart = uint(id);
  vec4 start = texelFetch(uStartPos, px, 0);
  vec3 n = normalize(texelFetch(uStartNormal, px, 0).xyz);
  int kind = int(start.w);
  // A pass's sample: one path on the object, the mean of uWallPaths on a wall (noisier per path).
  vec3 L = vec3(0.0);
  if (kind < 0) {
    gPass = uint(uPass);
    L = tracePath(start.xyz, n, uObjectAlbedo);
  } else {
    for (int j = 0; j < MAX_WALL_PATHS; j++) {
      if (j >= uWallPaths) break;
      gPass = uint(uPass * uWallPaths + j);
      L += tracePath(start.xyz, n, uWallAlbedo[kind]);
    }
    L /= float(uWallPaths);
  }
  float lum = dot(L, vec3(0.2126, 0.7152, 0.0722));
  outSum = prevSum + vec4(L, 1.0);
  outSq = prevSq + vec4(L * L, lum * lum);
}`;