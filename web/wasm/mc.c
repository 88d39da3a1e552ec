/* The WebAssembly engine's extraction: mc_extract (the mesh) and mc_cells (the cut cells); the
 * method, frames and calls are in mc.h. */

#include "mc.h"

/* ------------------------------------------------------------------------------------------ */
/* Extraction                                                                                 */

static float *positions, *normals;
static u32 *indices;
static size_t vertexCap, indexCap; /* in vertices, in indices */
static u32 *edgeIds;
static size_t edgeCap;
static i32 *aboveStamp, *aboveRows, *behindStamp, *behindRows;
static size_t aboveCap, behindCap;
static u32 vertexCount, indexCount;

EXPORT float *mc_positions(void) { return positions; }
EXPORT float *mc_normals(void) { return normals; }
EXPORT u32 *mc_indices(void) { return indices; }
EXPORT u32 mc_vertex_count(void) { return vertexCount; }
EXPORT u32 mc_index_count(void) { return indexCount; }

struct pass {
  double iso, sx, sy, sz, ox, oy, oz, hx, hy, hz;
  i32 kEnd;
};

static inline u32 task_of(i32 li, i32 lj, i32 lk) { return li | (lj << 3) | (lk << 6); }

/* Unit normal along -grad f into n[0..2]; where the gradient vanishes, the cut edge's own
 * direction says which way f falls (`rising`: f grows along the axis). */
static void set_normal(float *n, double gx, double gy, double gz, int axis, int rising) {
  double len2 = gx * gx + gy * gy + gz * gz;
  if (len2 > 0 && len2 < __builtin_inf()) {
    double scale = -1 / __builtin_sqrt(len2);
    n[0] = gx * scale;
    n[1] = gy * scale;
    n[2] = gz * scale;
  } else {
    float s = rising ? -1 : 1;
    n[0] = axis == 0 ? s : 0;
    n[1] = axis == 1 ? s : 0;
    n[2] = axis == 2 ? s : 0;
  }
}

/* Gradient at sample (i, j, k) in value per world unit: central inside, one-sided at the border. */
static void gradient(const struct pass *P, i32 i, i32 j, i32 k, size_t v, double *g) {
  size_t WH = (size_t)W * H;
  const float *f = volume;
  if (i > 0 && i < W - 1) g[0] = ((double)f[v + 1] - f[v - 1]) / (2 * P->sx);
  else if (i == 0) g[0] = ((double)f[v + 1] - f[v]) / P->sx;
  else g[0] = ((double)f[v] - f[v - 1]) / P->sx;
  if (j > 0 && j < H - 1) g[1] = ((double)f[v + W] - f[v - W]) / (2 * P->sy);
  else if (j == 0) g[1] = ((double)f[v + W] - f[v]) / P->sy;
  else g[1] = ((double)f[v] - f[v - W]) / P->sy;
  if (k > 0 && k < D - 1) g[2] = ((double)f[v + WH] - f[v - WH]) / (2 * P->sz);
  else if (k == 0) g[2] = ((double)f[v + WH] - f[v]) / P->sz;
  else g[2] = ((double)f[v] - f[v - WH]) / P->sz;
}

/* Vertex n on the cut edge from sample (i, j, k) along `axis`, anywhere in the volume. */
static void add_vertex(const struct pass *P, u32 n, i32 i, i32 j, i32 k, int axis) {
  size_t WH = (size_t)W * H;
  size_t v = (size_t)k * WH + (size_t)j * W + i;
  size_t step = axis == 0 ? 1 : axis == 1 ? (size_t)W : WH;
  size_t w = v + step;
  double f0 = volume[v];
  double f1 = volume[w];
  double t = (P->iso - f0) / (f1 - f0);
  float *p = positions + 3 * (size_t)n;
  p[0] = P->ox + (i + (axis == 0 ? t : 0)) * P->sx;
  p[1] = P->oy + (j + (axis == 1 ? t : 0)) * P->sy;
  p[2] = P->oz + (k + (axis == 2 ? t : 0)) * P->sz;
  double g[6];
  gradient(P, i, j, k, v, g);
  gradient(P, i + (axis == 0), j + (axis == 1), k + (axis == 2), w, g + 3);
  set_normal(normals + 3 * (size_t)n, g[0] + t * (g[3] - g[0]), g[1] + t * (g[4] - g[1]),
             g[2] + t * (g[5] - g[2]), axis, f1 > f0);
}

/* Vertex ids and tasks of a last cell's edges on the far faces x = W-1, y = H-1 and z = kEnd
 * (farFaceTasks in mc-bricks.js); `code` in the table's corner order. Returns the vertex count. */
static u32 far_face_tasks(u32 *tasks, i32 *ends, u32 nv, u32 first, i32 li, i32 lj, i32 lk, int lastI,
                          int lastJ, int lastK, int code, size_t e0, size_t e1, size_t W3) {
#define CUT(a, b) ((((code) >> (a)) & 1) != (((code) >> (b)) & 1))
#define ADD(entry, axis, task)                                   \
  do {                                                           \
    edgeIds[entry] = nv;                                         \
    tasks[ends[axis]++] = (task) | ((nv - first) << 9);          \
    nv++;                                                        \
  } while (0)
  if (lastI && CUT(1, 3)) ADD(e0 + 4, 1, task_of(li + 1, lj, lk));
  if (lastI && CUT(1, 5)) ADD(e0 + 5, 2, task_of(li + 1, lj, lk));
  if (lastJ && CUT(2, 3)) ADD(e0 + W3, 0, task_of(li, lj + 1, lk));
  if (lastJ && CUT(2, 6)) ADD(e0 + W3 + 2, 2, task_of(li, lj + 1, lk));
  if (lastK && CUT(4, 5)) ADD(e1, 0, task_of(li, lj, lk + 1));
  if (lastK && CUT(4, 6)) ADD(e1 + 1, 1, task_of(li, lj, lk + 1));
  if (lastI && lastJ && CUT(3, 7)) ADD(e0 + W3 + 5, 2, task_of(li + 1, lj + 1, lk));
  if (lastI && lastK && CUT(5, 7)) ADD(e1 + 4, 1, task_of(li + 1, lj, lk + 1));
  if (lastJ && lastK && CUT(6, 7)) ADD(e1 + W3, 0, task_of(li, lj + 1, lk + 1));
#undef ADD
#undef CUT
  return nv;
}

typedef float f32x4 __attribute__((vector_size(16), aligned(4)));
typedef int i32x4 __attribute__((vector_size(16)));

/* Bits b0..b3 of a 4-bit mask moved to bits 0, 4, 8, 12. */
static const u32 NIBBLES[16] = {
    0x0000, 0x0001, 0x0010, 0x0011, 0x0100, 0x0101, 0x0110, 0x0111,
    0x1000, 0x1001, 0x1010, 0x1011, 0x1100, 0x1101, 0x1110, 0x1111,
};

/* Sign word of the sample row at f: bit 4 s set where sample f[s] is inside (> iso). A full row
 * compares its first four samples in one SIMD compare. */
static inline u32 row_bits(const float *f, float isoF, i32 span) {
  if (span == BRICK) {
    const f32x4 row = *(const f32x4 *)f;
    const i32x4 inside = row > (f32x4){isoF, isoF, isoF, isoF};
    return NIBBLES[__builtin_wasm_bitmask_i32x4(inside)] | ((u32)(f[4] > isoF) << 16);
  }
  u32 bits = 0;
  for (i32 s = 0; s <= span; s++) bits |= (u32)(f[s] > isoF) << (4 * s);
  return bits;
}

/* The interior vertex loop of one edge axis: central differences everywhere (see mc.js). */
#define VERTEX_LOOP(AXIS, STEP, POS_X, POS_Y, POS_Z, AX, AY, AZ, GX, GY, GZ)                     \
  for (i32 q = AXIS * AXIS_TASKS; q < end##AXIS; q++) {                                        \
    u32 task = tasks[q];                                                                        \
    i32 li = task & 7;                                                                          \
    i32 lj = (task >> 3) & 7;                                                                   \
    i32 lk = (task >> 6) & 7;                                                                   \
    size_t v = vBrick + lk * WH + lj * (size_t)W + li;                                          \
    size_t w = v + (STEP);                                                                      \
    const float *f = volume;                                                                    \
    double f0 = f[v];                                                                           \
    double f1 = f[w];                                                                           \
    double t = (P->iso - f0) / (f1 - f0);                                                       \
    size_t p = 3 * (size_t)(first + (task >> 9));                                               \
    positions[p] = POS_X;                                                                       \
    positions[p + 1] = POS_Y;                                                                   \
    positions[p + 2] = POS_Z;                                                                   \
    double ax = AX, ay = AY, az = AZ;                                                           \
    double gx = (GX) * hx;                                                                      \
    double gy = (GY) * hy;                                                                      \
    double gz = (GZ) * hz;                                                                      \
    double len2 = gx * gx + gy * gy + gz * gz;                                                  \
    double scale = -1 / __builtin_sqrt(len2);                                                   \
    normals[p] = gx * scale;                                                                    \
    normals[p + 1] = gy * scale;                                                                \
    normals[p + 2] = gz * scale;                                                                \
    if (!(len2 > 0 && len2 < __builtin_inf())) set_normal(normals + p, gx, gy, gz, AXIS, f1 > f0); \
  }

/* Room for the sign words shared between neighbouring bricks (see brick_cut_cells), cleared;
 * -1 when memory ran out. */
static i32 prepare_neighbours(void) {
  if (aboveCap < (size_t)nbx * nby) {
    mc_free(aboveStamp);
    mc_free(aboveRows);
    aboveStamp = mc_alloc((size_t)nbx * nby * 4);
    aboveRows = mc_alloc((size_t)nbx * nby * ROW * 4);
    aboveCap = aboveStamp && aboveRows ? (size_t)nbx * nby : 0;
    if (!aboveCap) return -1;
  }
  if (behindCap < (size_t)nbx) {
    mc_free(behindStamp);
    mc_free(behindRows);
    behindStamp = mc_alloc((size_t)nbx * 4);
    behindRows = mc_alloc((size_t)nbx * ROW * 4);
    behindCap = behindStamp && behindRows ? (size_t)nbx : 0;
    if (!behindCap) return -1;
  }
  memset(aboveStamp, 0xff, (size_t)nbx * nby * 4);
  memset(behindStamp, 0xff, (size_t)nbx * 4);
  return 0;
}

/* A brick: its numbers along x, y, z, the sample ranges of its cells [x0, x1] x [y0, y1] x
 * [z0, z1] (x1 - x0 cells along x, ...), and the C-order index of its first sample. */
struct brick {
  i32 bx, by, bz, x0, x1, y0, y1, z0, z1;
  size_t v;
};

static u32 *cutList; /* the bricks cut by the isovalue of the extraction in progress */
static size_t cutCap;

/* The bricks of cell layers [kStart, kEnd) that isoF cuts (min <= isoF < max), highest (bz, by,
 * bx) first, the order brick_cut_cells needs, into cutList; their count, or -1 when memory ran out. */
static i32 list_cut_bricks(float isoF, i32 kStart, i32 kEnd) {
  const size_t total = (size_t)nbx * nby * nbz;
  if (cutCap < total) {
    cutList = grow_block(cutList, 0, 4 * total);
    cutCap = cutList ? total : 0;
    if (!cutList) return -1;
  }
  i32 n = 0;
  for (i32 bz = ceil_div(kEnd, BRICK) - 1; bz >= kStart / BRICK; bz--) {
    for (size_t b = ((size_t)bz + 1) * nby * nbx; b-- > (size_t)bz * nby * nbx;) {
      cutList[n] = (u32)b;
      n += bmax[b] > isoF && bmin[b] <= isoF;
    }
  }
  return n;
}

/* Brick number b of the volume, its cells cut off at cell layer kEnd. */
static inline struct brick brick_at(u32 b, i32 kEnd) {
  struct brick k;
  k.bx = (i32)(b % (u32)nbx);
  k.by = (i32)(b / (u32)nbx % (u32)nby);
  k.bz = (i32)(b / ((u32)nbx * (u32)nby));
  k.x0 = BRICK * k.bx;
  k.x1 = k.x0 + BRICK < W - 1 ? k.x0 + BRICK : W - 1;
  k.y0 = BRICK * k.by;
  k.y1 = k.y0 + BRICK < H - 1 ? k.y0 + BRICK : H - 1;
  k.z0 = BRICK * k.bz;
  k.z1 = k.z0 + BRICK < kEnd ? k.z0 + BRICK : kEnd;
  k.v = ((size_t)k.z0 * H + k.y0) * W + k.x0;
  return k;
}

/*
 * Steps (1) and (2) of a cut brick (see mc-index.js): the sign words of its sample rows (its top plane
 * and back rows from the bricks above and behind where those were cut, visited just before in
 * the descending order), its cell rows' corner words into cellWords; returns a bit per cut cell,
 * bit 16 lk + 4 lj + li.
 */
static inline u64 brick_cut_cells(const struct brick *k, float isoF, u32 *rowBits, u32 *cellWords) {
  const size_t WH = (size_t)W * H;
  const i32 bx = k->bx, by = k->by, bz = k->bz, y0 = k->y0, y1 = k->y1, z0 = k->z0, z1 = k->z1;
  const i32 span = k->x1 - k->x0;
  const size_t vBrick = k->v;
  /* (1) Sign words of the brick's sample rows; the top plane and back rows come from the
   * bricks above and behind where those were cut (visited just before). */
  const size_t column = (size_t)by * nbx + bx;
  const int fromAbove = z1 == z0 + BRICK && aboveStamp[column] == bz + 1;
  const int fromBehind = y1 == y0 + BRICK && behindStamp[bx] == bz * nby + by + 1;
  for (i32 lk = 0; lk <= z1 - z0; lk++) {
    if (lk == BRICK && fromAbove) {
      for (i32 lj = 0; lj <= BRICK; lj++) rowBits[BRICK * ROW + lj] = aboveRows[column * ROW + lj];
      continue;
    }
    for (i32 lj = 0; lj <= y1 - y0; lj++) {
      if (lj == BRICK && fromBehind) {
        rowBits[lk * ROW + BRICK] = behindRows[bx * ROW + lk];
        continue;
      }
      rowBits[lk * ROW + lj] = row_bits(volume + vBrick + lk * WH + lj * (size_t)W, isoF, span);
    }
  }
  aboveStamp[column] = bz;
  for (i32 lj = 0; lj <= y1 - y0; lj++) aboveRows[column * ROW + lj] = rowBits[lj];
  behindStamp[bx] = bz * nby + by;
  for (i32 lk = 0; lk <= z1 - z0; lk++) behindRows[bx * ROW + lk] = rowBits[lk * ROW];
  /* (2) Cut cells: a cell is cut unless its 8 corners (nibbles s and s + 1) agree. */
  const u32 cellMask = (1u << (4 * span)) - 1;
  u32 low = 0, high = 0;
  for (i32 lk = 0; lk < z1 - z0; lk++) {
    for (i32 lj = 0; lj < y1 - y0; lj++) {
      const i32 r = lk * ROW + lj;
      const u32 word = rowBits[r] | (rowBits[r + 1] << 1) | (rowBits[r + ROW] << 2) | (rowBits[r + ROW + 1] << 3);
      cellWords[4 * lk + lj] = word;
      u32 any = word | (word >> 1);
      any = (any | (any >> 2)) & 0x11111;
      u32 all = word & (word >> 1);
      all = all & (all >> 2) & 0x11111;
      const u32 cut = (any | (any >> 4)) & ~(all & (all >> 4)) & cellMask & 0x1111;
      const u32 bits4 = (cut | (cut >> 3) | (cut >> 6) | (cut >> 9)) & 0xF;
      if (lk < 2) low |= bits4 << (16 * lk + 4 * lj);
      else high |= bits4 << (16 * (lk - 2) + 4 * lj);
    }
  }
  return (u64)high << 32 | low;
}

/**
 * Extract the isosurface f = iso of the resident volume over cell layers [kStart, kEnd) (see
 * extract in mc.js). `iso` in double; `isoF` the largest float32 <= iso, so that float compares
 * `f > isoF` agree with double ones `f > iso`. Spacing and origin in world units, xyz.
 * Returns 0, or -1 when memory ran out (the mesh is then incomplete).
 */
EXPORT i32 mc_extract(double iso, float isoF, double sx, double sy, double sz, double ox, double oy, double oz,
                      i32 kStart, i32 kEnd) {
  struct pass pass = {iso, sx, sy, sz, ox, oy, oz, 0.5 / sx, 0.5 / sy, 0.5 / sz, kEnd};
  const struct pass *P = &pass;
  const double hx = P->hx, hy = P->hy, hz = P->hz;
  vertexCount = indexCount = 0;
  const size_t WH = (size_t)W * H;
  const i32 planeStride = 3 * W * H;
  const size_t W3 = 3 * (size_t)W;
  const i32 ringLength = RING_PLANES * planeStride;
  if (edgeCap < (size_t)ringLength) {
    edgeIds = grow_block(edgeIds, 0, (size_t)ringLength * 4);
    edgeCap = edgeIds ? ringLength : 0;
    if (!edgeIds) return -1;
  }
  if (offsetsW != W || offsetsPlane != planeStride) case_offsets(W, planeStride, ringLength);
  if (prepare_neighbours() != 0) return -1;
  u32 rowBits[ROW * ROW];
  u32 cellWords[BRICK * BRICK];
  u32 tasks[3 * AXIS_TASKS];
  u32 nv = 0;
  size_t ni = 0;
  const i32 bricks = list_cut_bricks(isoF, kStart, kEnd);
  if (bricks < 0) return -1;
  for (i32 q = 0; q < bricks; q++) {
    const struct brick k = brick_at(cutList[q], kEnd);
    const i32 x0 = k.x0, x1 = k.x1, y0 = k.y0, y1 = k.y1, z0 = k.z0, z1 = k.z1;
    if (nv + BRICK_VERTICES > vertexCap) {
      size_t cap = 2 * vertexCap > nv + BRICK_VERTICES ? 2 * vertexCap : nv + BRICK_VERTICES;
      if (cap < 1024) cap = 1024;
      positions = grow_block(positions, 12 * (size_t)nv, 12 * cap);
      normals = grow_block(normals, 12 * (size_t)nv, 12 * cap);
      vertexCap = positions && normals ? cap : 0;
      if (!vertexCap) return -1;
    }
    if (ni + BRICK_INDICES + 16 > indexCap) {
      size_t cap = 2 * indexCap > ni + BRICK_INDICES + 16 ? 2 * indexCap : ni + BRICK_INDICES + 16;
      if (cap < 1024) cap = 1024;
      indices = grow_block(indices, 4 * ni, 4 * cap);
      indexCap = indices ? cap : 0;
      if (!indexCap) return -1;
    }
    const size_t vBrick = k.v;
    const u64 cut = brick_cut_cells(&k, isoF, rowBits, cellWords);
    /* (3) The cut cells, highest (k, j, i) first: ids for their cut corner-0 edges, then
     * their triangles. */
    const u32 first = nv;
    i32 ends[3] = {0, AXIS_TASKS, 2 * AXIS_TASKS};
    const int far = x1 == W - 1 || y1 == H - 1 || z1 == kEnd;
    for (u64 m = cut; m != 0;) {
      const int bit = 63 - __builtin_clzll(m);
      m ^= 1ull << bit;
      const i32 li = bit & 3, lj = (bit >> 2) & 3, lk = bit >> 4;
      const u32 code = (cellWords[4 * lk + lj] >> (4 * li)) & 255;
      const i32 slot = (z0 + lk) & (RING_PLANES - 1);
      const size_t e0 = (size_t)slot * planeStride + (((size_t)(y0 + lj)) * W + x0 + li) * 3;
      const u32 task = task_of(li, lj, lk);
      u32 cut;
      edgeIds[e0] = nv;
      tasks[ends[0]] = task | ((nv - first) << 9);
      cut = (code ^ (code >> 4)) & 1;
      nv += cut;
      ends[0] += cut;
      edgeIds[e0 + 1] = nv;
      tasks[ends[1]] = task | ((nv - first) << 9);
      cut = (code ^ (code >> 1)) & 1;
      nv += cut;
      ends[1] += cut;
      edgeIds[e0 + 2] = nv;
      tasks[ends[2]] = task | ((nv - first) << 9);
      cut = (code ^ (code >> 2)) & 1;
      nv += cut;
      ends[2] += cut;
      if (far && (x0 + li == W - 2 || y0 + lj == H - 2 || z0 + lk == kEnd - 1)) {
        const size_t e1 = e0 + (size_t)((((slot + 1) & (RING_PLANES - 1)) - slot) * planeStride);
        nv = far_face_tasks(tasks, ends, nv, first, li, lj, lk, x0 + li == W - 2, y0 + lj == H - 2,
                            z0 + lk == kEnd - 1, TABLE_CODE[code], e0, e1, W3);
      }
      const i32 *o = OFFSETS + ((slot + 1) >> 3) * 4096 + code * 16;
      const u32 *ids = edgeIds + e0;
      const i32 count = CORNER_COUNT[code];
      u32 *out = indices + ni;
      out[0] = ids[o[0]];
      out[1] = ids[o[1]];
      out[2] = ids[o[2]];
      out[3] = ids[o[3]];
      out[4] = ids[o[4]];
      out[5] = ids[o[5]];
      out[6] = ids[o[6]];
      out[7] = ids[o[7]];
      out[8] = ids[o[8]];
      for (i32 q = 9; q < count; q++) out[q] = ids[o[q]];
      ni += count;
    }
    /* (4) The brick's vertices, one loop per edge axis; border bricks take the general path. */
    const i32 end0 = ends[0], end1 = ends[1], end2 = ends[2];
    if (x0 > 0 && x1 < W - 1 && y0 > 0 && y1 < H - 1 && z0 > 0 && z1 < D - 1) {
      const double px = ox + x0 * sx;
      const double py = oy + y0 * sy;
      const double pz = oz + z0 * sz;
      VERTEX_LOOP(0, 1, px + (li + t) * sx, py + lj * sy, pz + lk * sz,
                  f1 - f[v - 1], (double)f[v + W] - f[v - W], (double)f[v + WH] - f[v - WH],
                  ax + t * ((double)f[v + 2] - f0 - ax),
                  ay + t * ((double)f[v + 1 + W] - f[v + 1 - W] - ay),
                  az + t * ((double)f[v + 1 + WH] - f[v + 1 - WH] - az))
      VERTEX_LOOP(1, W, px + li * sx, py + (lj + t) * sy, pz + lk * sz,
                  (double)f[v + 1] - f[v - 1], f1 - f[v - W], (double)f[v + WH] - f[v - WH],
                  ax + t * ((double)f[w + 1] - f[w - 1] - ax),
                  ay + t * ((double)f[w + W] - f0 - ay),
                  az + t * ((double)f[w + WH] - f[w - WH] - az))
      VERTEX_LOOP(2, WH, px + li * sx, py + lj * sy, pz + (lk + t) * sz,
                  (double)f[v + 1] - f[v - 1], (double)f[v + W] - f[v - W], f1 - f[v - WH],
                  ax + t * ((double)f[w + 1] - f[w - 1] - ax),
                  ay + t * ((double)f[w + W] - f[w - W] - ay),
                  az + t * ((double)f[w + WH] - f0 - az))
    } else {
      for (int axis = 0; axis < 3; axis++) {
        for (i32 q = axis * AXIS_TASKS; q < ends[axis]; q++) {
          const u32 task = tasks[q];
          add_vertex(P, first + (task >> 9), x0 + (task & 7), y0 + ((task >> 3) & 7), z0 + ((task >> 6) & 7), axis);
        }
      }
    }
  }
  vertexCount = nv;
  indexCount = (u32)ni;
  return 0;
}

/* ------------------------------------------------------------------------------------------ */
/* Cut cells only, for extraction on the GPU                                                  */

#define BUCKETS 5 /* a cut cell makes 1 to 5 triangles */
static u32 *bucketCells[BUCKETS];
static u8 *bucketCases[BUCKETS];
static size_t bucketCap[BUCKETS];
static u32 bucketCount[BUCKETS];

EXPORT u32 *mc_bucket_cells(i32 t) { return bucketCells[t]; }
EXPORT u8 *mc_bucket_cases(i32 t) { return bucketCases[t]; }
EXPORT u32 mc_bucket_count(i32 t) { return bucketCount[t]; }

/**
 * The cut cells of the isosurface f = iso over cell layers [kStart, kEnd) (see extractCells in
 * mc.js), in BUCKETS lists by their triangle count t (bucket t - 1): each cell as the index of its
 * corner-0 sample plus sampleBase, and its case code in the case table's corner order. Same
 * visiting order as mc_extract (bricks and cells highest (k, j, i) first). `isoF` as in
 * mc_extract. Returns 0, or -1 when memory ran out.
 */
EXPORT i32 mc_cells(float isoF, i32 kStart, i32 kEnd, u32 sampleBase) {
  const size_t WH = (size_t)W * H;
  for (int t = 0; t < BUCKETS; t++) bucketCount[t] = 0;
  if (prepare_neighbours() != 0) return -1;
  u32 rowBits[ROW * ROW];
  u32 cellWords[BRICK * BRICK];
  const i32 bricks = list_cut_bricks(isoF, kStart, kEnd);
  if (bricks < 0) return -1;
  for (i32 q = 0; q < bricks; q++) {
    const struct brick k = brick_at(cutList[q], kEnd);
    for (int t = 0; t < BUCKETS; t++) {
      if (bucketCount[t] + BRICK * BRICK * BRICK <= bucketCap[t]) continue;
      size_t cap = 2 * bucketCap[t] > 1024 ? 2 * bucketCap[t] : 1024;
      bucketCells[t] = grow_block(bucketCells[t], 4 * (size_t)bucketCount[t], 4 * cap);
      bucketCases[t] = grow_block(bucketCases[t], bucketCount[t], cap);
      bucketCap[t] = bucketCells[t] && bucketCases[t] ? cap : 0;
      if (!bucketCap[t]) return -1;
    }
    const u64 cut = brick_cut_cells(&k, isoF, rowBits, cellWords);
    const u32 base = sampleBase + (u32)k.v;
    for (u64 m = cut; m != 0;) {
      const int bit = 63 - __builtin_clzll(m);
      m ^= 1ull << bit;
      const i32 li = bit & 3, lj = (bit >> 2) & 3, lk = bit >> 4;
      const u32 code = TABLE_CODE[(cellWords[4 * lk + lj] >> (4 * li)) & 255];
      const int t = CASE_COUNTS[code] - 1;
      const u32 n = bucketCount[t]++;
      bucketCells[t][n] = base + li + lj * (u32)W + lk * (u32)WH;
      bucketCases[t][n] = code;
    }
  }
  return 0;
}
