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

/* Vertex ids and tasks of a last cell's edges on the far faces x = W-1, y = H-1 and z = kEnd
 * (farFaceTasks in bricks.js); `code` in the table's corner order. Returns the vertex count. */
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

/* ------------------------------------------------------------------------------------------ */
/* The passes per sample type (mc_typed.h), and the exports that pick one for the resident volume */

typedef unsigned short u16;
typedef unsigned short u16x4 __attribute__((vector_size(8), aligned(2)));
typedef unsigned char u8x4 __attribute__((vector_size(4), aligned(1)));

#define SAMPLE float
#define SUFFIX f32
#define LOAD4(p) (*(const f32x4 *)(p))
#include "mc_typed.h"
#undef SAMPLE
#undef SUFFIX
#undef LOAD4

#define SAMPLE u16
#define SUFFIX u16
#define LOAD4(p) __builtin_convertvector(*(const u16x4 *)(p), f32x4)
#include "mc_typed.h"
#undef SAMPLE
#undef SUFFIX
#undef LOAD4

#define SAMPLE u8
#define SUFFIX u8
#define LOAD4(p) __builtin_convertvector(*(const u8x4 *)(p), f32x4)
#include "mc_typed.h"
#undef SAMPLE
#undef SUFFIX
#undef LOAD4

/**
 * Extract the isosurface f = iso of the resident volume over cell layers [kStart, kEnd) (see
 * extract in mc.js), in the units of its stored samples. `iso` in double; `isoF` the largest
 * float32 <= iso, so that float compares `f > isoF` agree with double ones `f > iso`. Spacing and
 * origin in world units, xyz. Returns 0, or -1 when memory ran out (the mesh is then incomplete).
 */
EXPORT i32 mc_extract(double iso, float isoF, double sx, double sy, double sz, double ox, double oy, double oz,
                      i32 kStart, i32 kEnd) {
  if (sampleType == SAMPLE_U16) return extract_u16(iso, isoF, sx, sy, sz, ox, oy, oz, kStart, kEnd);
  if (sampleType == SAMPLE_U8) return extract_u8(iso, isoF, sx, sy, sz, ox, oy, oz, kStart, kEnd);
  return extract_f32(iso, isoF, sx, sy, sz, ox, oy, oz, kStart, kEnd);
}

/**
 * The cut cells of the isosurface f = iso over cell layers [kStart, kEnd) (see extractCells in
 * mc.js), in BUCKETS lists by their triangle count t (bucket t - 1): each cell as the index of its
 * corner-0 sample plus sampleBase, and its case code in the case table's corner order. Same
 * visiting order as mc_extract (bricks and cells highest (k, j, i) first). `isoF` as in
 * mc_extract. Returns 0, or -1 when memory ran out.
 */
EXPORT i32 mc_cells(float isoF, i32 kStart, i32 kEnd, u32 sampleBase) {
  if (sampleType == SAMPLE_U16) return cells_u16(isoF, kStart, kEnd, sampleBase);
  if (sampleType == SAMPLE_U8) return cells_u8(isoF, kStart, kEnd, sampleBase);
  return cells_f32(isoF, kStart, kEnd, sampleBase);
}
