/* The extraction of mc.c for one sample type: included once per type by mc.c, with SAMPLE the
 * C type of the resident volume's samples, SUFFIX the names' suffix and LOAD4(p) four samples
 * from p as an f32x4. Every sample is read as it is stored and widened to float or double where it
 * is used, so the arithmetic, and the mesh, of a volume of whole numbers is the same whichever
 * type holds them (see mc.h). */

#define CAT_(a, b) a##_##b
#define CAT(a, b) CAT_(a, b)
#define TYPED(name) CAT(name, SUFFIX)

/* Gradient at sample (i, j, k) in value per world unit: central inside, one-sided at the border. */
static void TYPED(gradient)(const struct pass *P, i32 i, i32 j, i32 k, size_t v, double *g) {
  size_t WH = (size_t)W * H;
  const SAMPLE *f = (const SAMPLE *)volume;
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
static void TYPED(add_vertex)(const struct pass *P, u32 n, i32 i, i32 j, i32 k, int axis) {
  size_t WH = (size_t)W * H;
  size_t v = (size_t)k * WH + (size_t)j * W + i;
  size_t step = axis == 0 ? 1 : axis == 1 ? (size_t)W : WH;
  size_t w = v + step;
  const SAMPLE *f = (const SAMPLE *)volume;
  double f0 = f[v];
  double f1 = f[w];
  double t = (P->iso - f0) / (f1 - f0);
  float *p = positions + 3 * (size_t)n;
  p[0] = P->ox + (i + (axis == 0 ? t : 0)) * P->sx;
  p[1] = P->oy + (j + (axis == 1 ? t : 0)) * P->sy;
  p[2] = P->oz + (k + (axis == 2 ? t : 0)) * P->sz;
  double g[6];
  TYPED(gradient)(P, i, j, k, v, g);
  TYPED(gradient)(P, i + (axis == 0), j + (axis == 1), k + (axis == 2), w, g + 3);
  set_normal(normals + 3 * (size_t)n, g[0] + t * (g[3] - g[0]), g[1] + t * (g[4] - g[1]),
             g[2] + t * (g[5] - g[2]), axis, f1 > f0);
}

/* Sign word of the sample row at f: bit 4 s set where sample f[s] is inside (> iso). A full row
 * compares its first four samples in one SIMD compare. */
static inline u32 TYPED(row_bits)(const SAMPLE *f, float isoF, i32 span) {
  if (span == BRICK) {
    const f32x4 row = LOAD4(f);
    const i32x4 inside = row > (f32x4){isoF, isoF, isoF, isoF};
    return NIBBLES[__builtin_wasm_bitmask_i32x4(inside)] | ((u32)(f[4] > isoF) << 16);
  }
  u32 bits = 0;
  for (i32 s = 0; s <= span; s++) bits |= (u32)(f[s] > isoF) << (4 * s);
  return bits;
}

/* The interior vertex loop of one edge axis: central differences everywhere (see mc.js). */
#undef VERTEX_LOOP
#define VERTEX_LOOP(AXIS, STEP, POS_X, POS_Y, POS_Z, AX, AY, AZ, GX, GY, GZ)                     \
  for (i32 q = AXIS * AXIS_TASKS; q < end##AXIS; q++) {                                        \
    u32 task = tasks[q];                                                                        \
    i32 li = task & 7;                                                                          \
    i32 lj = (task >> 3) & 7;                                                                   \
    i32 lk = (task >> 6) & 7;                                                                   \
    size_t v = vBrick + lk * WH + lj * (size_t)W + li;                                          \
    size_t w = v + (STEP);                                                                      \
    const SAMPLE *f = (const SAMPLE *)volume;                                                   \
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

/*
 * Steps (1) and (2) of a cut brick (see brick-index.js): the sign words of its sample rows (its top plane
 * and back rows from the bricks above and behind where those were cut, visited just before in
 * the descending order), its cell rows' corner words into cellWords; returns a bit per cut cell,
 * bit 16 lk + 4 lj + li.
 */
static inline u64 TYPED(brick_cut_cells)(const struct brick *k, float isoF, u32 *rowBits, u32 *cellWords) {
  const size_t WH = (size_t)W * H;
  const i32 bx = k->bx, by = k->by, bz = k->bz, y0 = k->y0, y1 = k->y1, z0 = k->z0, z1 = k->z1;
  const i32 span = k->x1 - k->x0;
  const size_t vBrick = k->v;
  const SAMPLE *samples = (const SAMPLE *)volume;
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
      rowBits[lk * ROW + lj] = TYPED(row_bits)(samples + vBrick + lk * WH + lj * (size_t)W, isoF, span);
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

/* mc_extract (mc.c) of a volume of SAMPLE samples. */
static i32 TYPED(extract)(double iso, float isoF, double sx, double sy, double sz, double ox, double oy, double oz,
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
    const u64 cut = TYPED(brick_cut_cells)(&k, isoF, rowBits, cellWords);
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
          TYPED(add_vertex)(P, first + (task >> 9), x0 + (task & 7), y0 + ((task >> 3) & 7), z0 + ((task >> 6) & 7), axis);
        }
      }
    }
  }
  vertexCount = nv;
  indexCount = (u32)ni;
  return 0;
}

/* mc_cells (mc.c) of a volume of SAMPLE samples. */
static i32 TYPED(cells)(float isoF, i32 kStart, i32 kEnd, u32 sampleBase) {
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
    const u64 cut = TYPED(brick_cut_cells)(&k, isoF, rowBits, cellWords);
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

#undef TYPED
#undef CAT
#undef CAT_
