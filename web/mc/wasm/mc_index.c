/* The WebAssembly engine's memory, case table, resident volume and brick index (see mc.h). */

#include "mc.h"
/* ------------------------------------------------------------------------------------------ */
/* Memory: a table of live blocks, sorted by address; first fit between them, else at the end. */

extern u8 __heap_base;
#define MAX_BLOCKS 64
#define PAGE 65536u

static struct { size_t at, size; } blocks[MAX_BLOCKS];
static int nblocks;

void *memcpy(void *dst, const void *src, size_t n) {
  __builtin_memcpy(dst, src, n); /* memory.copy (bulk memory) */
  return dst;
}

void *memset(void *dst, int c, size_t n) {
  __builtin_memset(dst, c, n); /* memory.fill */
  return dst;
}

/** A block of `size` bytes aligned to 16, or 0 when memory cannot grow that far. */
EXPORT void *mc_alloc(size_t size) {
  if (nblocks == MAX_BLOCKS) return 0;
  size = (size + 15) & ~(size_t)15;
  if (size == 0) size = 16;
  size_t start = ((size_t)&__heap_base + 15) & ~(size_t)15;
  int slot = 0;
  for (; slot < nblocks; slot++) {
    if (blocks[slot].at - start >= size) break;
    start = blocks[slot].at + blocks[slot].size;
  }
  if (slot == nblocks) {
    size_t have = __builtin_wasm_memory_size(0) * (size_t)PAGE;
    if (start + size < start) return 0;
    if (start + size > have) {
      size_t pages = (start + size - have + PAGE - 1) / PAGE;
      if (__builtin_wasm_memory_grow(0, pages) == (size_t)-1) return 0;
    }
  }
  for (int s = nblocks; s > slot; s--) blocks[s] = blocks[s - 1];
  blocks[slot].at = start;
  blocks[slot].size = size;
  nblocks++;
  return (void *)start;
}

EXPORT void mc_free(void *p) {
  for (int s = 0; s < nblocks; s++) {
    if (blocks[s].at == (size_t)p) {
      for (int t = s; t + 1 < nblocks; t++) blocks[t] = blocks[t + 1];
      nblocks--;
      return;
    }
  }
}

/* See mc.h. */
void *grow_block(void *p, size_t used, size_t size) {
  void *q = mc_alloc(size);
  if (q && used) memcpy(q, p, used);
  mc_free(p);
  return q;
}

/* ------------------------------------------------------------------------------------------ */
/* The case table, from mc.js's (mc_init): edge e = 4 axis + n from its owner corner.          */

static u8 EDGE_AXIS[12], EDGE_OWNER[12];
u8 CASE_TABLE[256 + 256 * 16];
u8 TABLE_CODE[256];   /* nibble-order code p = 4 dx + dy + 2 dz -> the table's code */
u8 CORNER_COUNT[256]; /* nibble-order code -> 3 x its triangle count */
i32 OFFSETS[2 * 256 * 16];
i32 offsetsW = -1, offsetsPlane = -1;

/** Where mc_init reads the case table: 256 triangle counts, then 256 x 16 edge ids. */
EXPORT u8 *mc_case_table(void) {
  return CASE_TABLE;
}

EXPORT void mc_init(void) {
  int e = 0;
  for (int axis = 0; axis < 3; axis++) {
    for (int c = 0; c < 8; c++) {
      if (((c >> axis) & 1) == 0) {
        EDGE_AXIS[e] = axis;
        EDGE_OWNER[e] = c;
        e++;
      }
    }
  }
  u8 nibbleCorner[8];
  for (int c = 0; c < 8; c++) nibbleCorner[4 * (c & 1) + ((c >> 1) & 1) + 2 * ((c >> 2) & 1)] = c;
  for (int p = 0; p < 256; p++) {
    int code = 0;
    for (int b = 0; b < 8; b++) if ((p >> b) & 1) code |= 1 << nibbleCorner[b];
    TABLE_CODE[p] = code;
    CORNER_COUNT[p] = 3 * CASE_COUNTS[code];
  }
  offsetsW = offsetsPlane = -1;
}

/* Offsets in edgeIds of every case's triangle corners from the cell's corner-0 entry (see
 * caseOffsets in bricks.js): [0, 4096) where plane k + 1 follows plane k in the ring, [4096, 8192)
 * where plane k is the ring's last; unused corners point at the cell's own x edge. */
void case_offsets(i32 W, i32 planeStride, i32 ringLength) {
  memset(OFFSETS, 0, sizeof OFFSETS);
  for (int p = 0; p < 256; p++) {
    for (int q = 0; q < CORNER_COUNT[p]; q++) {
      int e = CASE_EDGES[TABLE_CODE[p] * 16 + q];
      int c = EDGE_OWNER[e];
      i32 inPlane = (((c >> 1) & 1) * W + (c & 1)) * 3 + EDGE_AXIS[e];
      i32 up = (c >> 2) & 1;
      OFFSETS[p * 16 + q] = inPlane + up * planeStride;
      OFFSETS[4096 + p * 16 + q] = inPlane + up * (planeStride - ringLength);
    }
  }
  offsetsW = W;
  offsetsPlane = planeStride;
}

/* ------------------------------------------------------------------------------------------ */
/* The resident volume and its brick index                                                   */

void *volume;
i32 sampleType;
i32 W, H, D, nbx, nby, nbz;
float *bmin, *bmax;
static float rangeLo, rangeHi;


/**
 * Room for a W x H x D volume of `type` samples (SAMPLE_F32, SAMPLE_U16, SAMPLE_U8) and its brick
 * index; returns where to write the samples (0 if out of memory).
 */
EXPORT void *mc_volume(i32 w, i32 h, i32 d, i32 type) {
  mc_free(volume);
  mc_free(bmin);
  mc_free(bmax);
  volume = 0;
  bmin = bmax = 0;
  W = w;
  H = h;
  D = d;
  nbx = ceil_div(W - 1, BRICK);
  nby = ceil_div(H - 1, BRICK);
  nbz = ceil_div(D - 1, BRICK);
  size_t bricks = (size_t)nbx * nby * nbz;
  sampleType = type;
  volume = mc_alloc((size_t)W * H * D * (type == SAMPLE_U16 ? 2 : type == SAMPLE_U8 ? 1 : 4));
  bmin = mc_alloc(bricks * 4);
  bmax = mc_alloc(bricks * 4);
  if (!volume || !bmin || !bmax) return 0;
  return volume;
}

EXPORT float *mc_brick_min(void) { return bmin; }
EXPORT float *mc_brick_max(void) { return bmax; }
EXPORT float mc_range_lo(void) { return rangeLo; }
EXPORT float mc_range_hi(void) { return rangeHi; }

static inline float fmin_(float a, float b) { return b < a ? b : a; }
static inline float fmax_(float a, float b) { return b > a ? b : a; }

/* The min/max of the samples of each brick's x span of one sample row, per sample type. */
#define ROW_RANGE(NAME, T)                                                \
  static void NAME(const T *row, float *rowMin, float *rowMax) {         \
    for (i32 bx = 0; bx < nbx; bx++) {                                    \
      i32 end = BRICK * bx + BRICK < W - 1 ? BRICK * bx + BRICK : W - 1; \
      float lo = row[BRICK * bx];                                         \
      float hi = lo;                                                      \
      for (i32 v = BRICK * bx + 1; v <= end; v++) {                       \
        lo = fmin_(lo, row[v]);                                           \
        hi = fmax_(hi, row[v]);                                           \
      }                                                                   \
      rowMin[bx] = lo;                                                    \
      rowMax[bx] = hi;                                                    \
    }                                                                     \
  }
ROW_RANGE(row_range_f32, float)
ROW_RANGE(row_range_u16, unsigned short)
ROW_RANGE(row_range_u8, u8)
#undef ROW_RANGE

/**
 * The min/max of each brick's samples (as buildIndex in mc.js) and the volume's range; returns the
 * number of non-finite samples (the index is then meaningless; whole-number types have none).
 */
EXPORT i32 mc_index(void) {
  static float rowMin[1 << 14], rowMax[1 << 14];
  if (nbx > (1 << 14)) return -1;
  size_t n = (size_t)nbx * nby * nbz;
  for (size_t b = 0; b < n; b++) {
    bmin[b] = __builtin_inff();
    bmax[b] = -__builtin_inff();
  }
  u32 bad = 0;
  for (i32 k = 0; k < D; k++) {
    i32 bz1 = k / BRICK < nbz - 1 ? k / BRICK : nbz - 1;
    i32 bz0 = k % BRICK == 0 && k > 0 ? bz1 - 1 : bz1;
    for (i32 j = 0; j < H; j++) {
      const size_t at = ((size_t)k * H + j) * W;
      if (sampleType == SAMPLE_U16) {
        row_range_u16((const unsigned short *)volume + at, rowMin, rowMax);
      } else if (sampleType == SAMPLE_U8) {
        row_range_u8((const u8 *)volume + at, rowMin, rowMax);
      } else {
        const float *row = (const float *)volume + at;
        row_range_f32(row, rowMin, rowMax);
        for (i32 i = 0; i < W; i++) {
          u32 bits;
          __builtin_memcpy(&bits, row + i, 4);
          bad += (bits & 0x7f800000u) == 0x7f800000u; /* NaN or infinite */
        }
      }
      i32 by1 = j / BRICK < nby - 1 ? j / BRICK : nby - 1;
      i32 by0 = j % BRICK == 0 && j > 0 ? by1 - 1 : by1;
      for (i32 bz = bz0; bz <= bz1; bz++) {
        for (i32 by = by0; by <= by1; by++) {
          float *mn = bmin + ((size_t)bz * nby + by) * nbx;
          float *mx = bmax + ((size_t)bz * nby + by) * nbx;
          for (i32 bx = 0; bx < nbx; bx++) {
            mn[bx] = fmin_(mn[bx], rowMin[bx]);
            mx[bx] = fmax_(mx[bx], rowMax[bx]);
          }
        }
      }
    }
  }
  float lo = __builtin_inff();
  float hi = -__builtin_inff();
  for (size_t b = 0; b < n; b++) {
    lo = fmin_(lo, bmin[b]);
    hi = fmax_(hi, bmax[b]);
  }
  rangeLo = lo;
  rangeHi = hi;
  return (i32)bad;
}

