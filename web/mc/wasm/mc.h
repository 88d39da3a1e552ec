#ifndef MC_H
#define MC_H
/*
 * mc.h: what the two halves of the WebAssembly engine share.
 *
 * Marching cubes for the viewer, in C for WebAssembly (wasm32, freestanding: no libc).
 *
 * The same algorithm as web/mc/mc.js, step for step, so that the two give the same mesh: the same
 * vertices in the same order, the same triangles, positions and normals equal to the last bit
 * (both compute in double and round to float32 at the store). Read web/mc/mc.js (and the modules it
 * imports: tables.js, brick-index.js, bricks.js) for the method:
 * the 4^3 brick min/max index, the one descending pass over the cut bricks, nibble sign words,
 * vertex ids in a ring of z planes, far-face edges, gradient normals along -grad f.
 *
 * Frames: the volume is C-order values[k][j][i] = (z, y, x) of W x H x D samples, each a float32, a
 * uint16 or a uint8 (sampleType; the isovalue is in the same units as the stored samples); sample
 * (k, j, i) sits at world origin + (i sx, j sy, k sz). Positions and normals are world xyz.
 * mc_typed.h holds the passes that read the samples, compiled once per type.
 *
 * The glue (web/mc/wasm.js) owns the calls: mc_init with mc.js's case table, mc_volume to place a
 * volume in this module's memory, mc_index to build its brick index (or mc_brick_min/max to take
 * one built elsewhere), mc_extract per isovalue, then mc_positions/normals/indices and the counts.
 * Memory comes from a small block allocator over the linear memory, grown with memory.grow; the
 * JS side must re-read `memory.buffer` after every call (growth replaces it).
 */

typedef unsigned int u32;
typedef int i32;
typedef unsigned char u8;
typedef unsigned long long u64;
typedef unsigned long size_t;

#define EXPORT __attribute__((visibility("default")))

#define BRICK 4
#define ROW (BRICK + 1)
#define RING_PLANES 8
#define AXIS_TASKS 128
#define BRICK_VERTICES (3 * ROW * ROW * ROW)
#define BRICK_INDICES (15 * BRICK * BRICK * BRICK)


/* ------------------------------------------------------------------------------------------ */
/* Shared by mc_index.c (memory, case table, the resident volume and its brick index) and mc.c */
/* (extraction); the build links both with LTO, so calls across them inline as within one.     */

extern u8 TABLE_CODE[256];   /* nibble-order code p = 4 dx + dy + 2 dz -> the table's code */
extern u8 CORNER_COUNT[256]; /* nibble-order code -> 3 x its triangle count */
extern i32 OFFSETS[2 * 256 * 16];
extern i32 offsetsW, offsetsPlane;
extern u8 CASE_TABLE[256 + 256 * 16]; /* mc.js's caseTable: counts, then edges */
#define CASE_COUNTS CASE_TABLE
#define CASE_EDGES (CASE_TABLE + 256)
enum { SAMPLE_F32 = 0, SAMPLE_U16 = 1, SAMPLE_U8 = 2 };
extern void *volume; /* the resident samples, of sampleType */
extern i32 sampleType;
extern i32 W, H, D, nbx, nby, nbz;
extern float *bmin, *bmax;

void *memcpy(void *dst, const void *src, size_t n);
void *memset(void *dst, int c, size_t n);
/** A block of `size` bytes aligned to 16, or 0 when memory cannot grow that far. */
EXPORT void *mc_alloc(size_t size);
EXPORT void mc_free(void *p);
/** `p` (of `used` bytes kept) grown to hold `size` bytes; 0 (and p freed) when out of memory. */
void *grow_block(void *p, size_t used, size_t size);
/* Offsets in edgeIds of every case's triangle corners from the cell's corner-0 entry. */
void case_offsets(i32 W, i32 planeStride, i32 ringLength);

static inline i32 ceil_div(i32 a, i32 b) { return (a + b - 1) / b; }

#endif
