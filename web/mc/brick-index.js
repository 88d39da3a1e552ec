/**
 * The brick index of marching cubes (web/mc/mc.js): the checks of a volume, the min/max of every
 * brick of 4^3 cells (`buildIndex`, once per volume), and per isovalue the bricks it cuts
 * (`listCutBricks`, `brickAt`) and the cut cells of each such brick as bits (`brickCutCells`).
 * Frames and conventions as in mc.js.
 */

import { BRICK, VolumeShapeError, VolumeValueError } from './tables.js';

/**
 * Throws VolumeShapeError unless `volume` is a Float32Array, Uint16Array or Uint8Array of W*H*D
 * samples, each dim >= 2. Whole-number samples are stored values (the page maps them to values
 * by a scale and offset, web/page/loader.js); the engines extract them in their own units.
 */
export function checkVolume(volume, dims) {
  if (!(volume instanceof Float32Array || volume instanceof Uint16Array || volume instanceof Uint8Array)) {
    throw new VolumeShapeError('volume must be a Float32Array, Uint16Array or Uint8Array');
  }
  if (!dims || dims.length !== 3) throw new VolumeShapeError('dims must be [W, H, D]');
  const [W, H, D] = dims;
  for (const n of dims) {
    if (!Number.isInteger(n) || n < 2) throw new VolumeShapeError(`dims ${dims} must be integers >= 2`);
  }
  if (volume.length !== W * H * D) {
    throw new VolumeShapeError(`dims ${W}x${H}x${D} need ${W * H * D} samples, volume has ${volume.length}`);
  }
}

/**
 * Min and max of the samples of every brick of 4^3 cells, for skipping bricks an isovalue misses.
 *
 * Parameters
 * ----------
 * volume : Float32Array, Uint16Array or Uint8Array, length W*H*D, C-order (z, y, x)
 * dims : [W, H, D] sample counts along x, y, z
 *
 * Returns
 * -------
 * { dims, bricks: [nbx, nby, nbz], min: Float32Array, max: Float32Array, lo, hi }
 *   min/max are indexed ((bz * nby + by) * nbx + bx); brick b covers cells [4b, 4b + 4) and the
 *   samples [4b, 4b + 4] along each axis (clipped to the volume). lo/hi: the whole volume's range.
 *
 * Raises
 * ------
 * VolumeShapeError if the buffer does not hold W*H*D samples of those types or a dim is below 2.
 * VolumeValueError if a sample is NaN or infinite (the sample's side of the isovalue is undefined).
 */
export function buildIndex(volume, dims) {
  checkVolume(volume, dims);
  const [W, H, D] = dims;
  const nbx = Math.ceil((W - 1) / BRICK);
  const nby = Math.ceil((H - 1) / BRICK);
  const nbz = Math.ceil((D - 1) / BRICK);
  const plane = nby * nbx;
  const min = new Float32Array(nbz * plane).fill(Infinity);
  const max = new Float32Array(nbz * plane).fill(-Infinity);
  // Per sample row, the min/max of each brick's x span; then folded into every brick whose y and z
  // spans hold the row (rows on a brick boundary belong to two bricks along each axis).
  // Math.min/max are branch-free (noisy data would mispredict compares) and carry NaN through.
  const rowMin = new Float32Array(nbx);
  const rowMax = new Float32Array(nbx);
  for (let k = 0; k < D; k++) {
    const bz1 = Math.min((k / BRICK) | 0, nbz - 1);
    const bz0 = k % BRICK === 0 && k > 0 ? bz1 - 1 : bz1;
    for (let j = 0; j < H; j++) {
      const v0 = (k * H + j) * W;
      for (let bx = 0; bx < nbx; bx++) {
        const end = v0 + Math.min(BRICK * bx + BRICK, W - 1);
        let lo = volume[v0 + BRICK * bx];
        let hi = lo;
        for (let v = v0 + BRICK * bx + 1; v <= end; v++) {
          const f = volume[v];
          lo = Math.min(lo, f);
          hi = Math.max(hi, f);
        }
        rowMin[bx] = lo;
        rowMax[bx] = hi;
      }
      const by1 = Math.min((j / BRICK) | 0, nby - 1);
      const by0 = j % BRICK === 0 && j > 0 ? by1 - 1 : by1;
      for (let bz = bz0; bz <= bz1; bz++) {
        for (let by = by0; by <= by1; by++) {
          const b0 = (bz * nby + by) * nbx;
          for (let bx = 0; bx < nbx; bx++) {
            min[b0 + bx] = Math.min(min[b0 + bx], rowMin[bx]);
            max[b0 + bx] = Math.max(max[b0 + bx], rowMax[bx]);
          }
        }
      }
    }
  }
  let lo = Infinity;
  let hi = -Infinity;
  for (let b = 0; b < min.length; b++) {
    lo = Math.min(lo, min[b]);
    hi = Math.max(hi, max[b]);
  }
  if (!(Number.isFinite(lo) && Number.isFinite(hi))) {
    let bad = 0;
    for (let v = 0; v < volume.length; v++) if (!Number.isFinite(volume[v])) bad++;
    throw new VolumeValueError(`volume has ${bad} non-finite samples (NaN or infinite): replace them before extracting`);
  }
  return { dims: [W, H, D], bricks: [nbx, nby, nbz], min, max, lo, hi };
}

/** Sample rows per brick side. */
export const ROW = BRICK + 1;

// A brick in an Int32Array (brickAt): its numbers along x, y, z, the sample ranges of its cells
// [x0, x1] x [y0, y1] x [z0, z1], and the C-order index of its first sample.
export const [BOX_BX, BOX_BY, BOX_BZ, BOX_X0, BOX_X1, BOX_Y0, BOX_Y1, BOX_Z0, BOX_Z1, BOX_V, BOX_LENGTH] = Array.from({ length: 11 }, (_, i) => i);

/**
 * The bricks of cell layers [kStart, kEnd) that `iso` cuts (min <= iso < max), highest (bz, by,
 * bx) first (the order brickCutCells needs), into buffers.cutList; returns their count.
 */
export function listCutBricks(index, iso, kStart, kEnd, buffers) {
  const [nbx, nby, nbz] = index.bricks;
  if (buffers.cutList.length < nbx * nby * nbz) buffers.cutList = new Int32Array(nbx * nby * nbz);
  const list = buffers.cutList;
  const { min, max } = index;
  let n = 0;
  for (let bz = Math.ceil(kEnd / BRICK) - 1; bz >= kStart / BRICK; bz--) {
    for (let b = (bz + 1) * nby * nbx - 1; b >= bz * nby * nbx; b--) {
      list[n] = b;
      n += (max[b] > iso && min[b] <= iso) ? 1 : 0;
    }
  }
  return n;
}

/** Brick number `b` of the index's volume (dims W x H), its cells cut off at layer kEnd, into `box`. */
export function brickAt(b, index, W, H, kEnd, box) {
  const [nbx, nby] = index.bricks;
  const bx = b % nbx;
  const by = Math.floor(b / nbx) % nby;
  const bz = Math.floor(b / (nbx * nby));
  box[BOX_BX] = bx;
  box[BOX_BY] = by;
  box[BOX_BZ] = bz;
  box[BOX_X0] = BRICK * bx;
  box[BOX_X1] = Math.min(BRICK * bx + BRICK, W - 1);
  box[BOX_Y0] = BRICK * by;
  box[BOX_Y1] = Math.min(BRICK * by + BRICK, H - 1);
  box[BOX_Z0] = BRICK * bz;
  box[BOX_Z1] = Math.min(BRICK * bz + BRICK, kEnd);
  box[BOX_V] = (BRICK * bz * H + BRICK * by) * W + BRICK * bx;
}

/**
 * Room in `buffers` for the sign words shared between neighbouring bricks, cleared: the
 * bottom-plane words of the last cut brick of each (bx, by) column, with its bz; the front-row
 * words of the last cut brick of each bx, with its bz * nby + by.
 */
export function prepareNeighbours(buffers, nbx, nby) {
  if (buffers.aboveStamp.length < nbx * nby) {
    buffers.aboveStamp = new Int32Array(nbx * nby);
    buffers.aboveRows = new Int32Array(nbx * nby * ROW);
  }
  if (buffers.behindStamp.length < nbx) {
    buffers.behindStamp = new Int32Array(nbx);
    buffers.behindRows = new Int32Array(nbx * ROW);
  }
  buffers.aboveStamp.fill(-1);
  buffers.behindStamp.fill(-1);
}

/**
 * Steps (1) and (2) of the cut brick in buffers.box (brickAt; see extractBricks in bricks.js):
 * the sign words of its sample rows into buffers.rowBits, its cell rows' corner words into
 * buffers.cellWords, and its cut cells as bits into buffers.cut: [0] for cell layers 0 and 1
 * (bit 16 (lk & 1) + 4 lj + li), [1] for 2 and 3.
 * Bricks must come in extractBricks' descending order (the words of the bricks above and behind
 * are reused).
 */
export function brickCutCells(volume, W, WH, iso, buffers, nbx, nby) {
  // Read per sample row, so taken as locals: V8 checks each read of an exported or imported binding.
  const side = BRICK;
  const row = ROW;
  const { rowBits, cellWords, aboveStamp, aboveRows, behindStamp, behindRows, box } = buffers;
  const bx = box[BOX_BX], by = box[BOX_BY], bz = box[BOX_BZ], y0 = box[BOX_Y0], y1 = box[BOX_Y1], z0 = box[BOX_Z0], z1 = box[BOX_Z1];
  const span = box[BOX_X1] - box[BOX_X0];
  const vBrick = box[BOX_V];
  // (1) Sign words of the brick's (z1 - z0 + 1) x (y1 - y0 + 1) sample rows. Its top plane is
  // the bottom plane of the brick above, its back rows the front rows of the brick behind:
  // where those were cut (visited just before, in descending order), their words are reused.
  const column = by * nbx + bx;
  const fromAbove = z1 === z0 + side && aboveStamp[column] === bz + 1;
  const fromBehind = y1 === y0 + side && behindStamp[bx] === bz * nby + by + 1;
  for (let lk = 0; lk <= z1 - z0; lk++) {
    if (lk === side && fromAbove) {
      for (let lj = 0; lj <= side; lj++) rowBits[side * row + lj] = aboveRows[column * row + lj];
      continue;
    }
    for (let lj = 0; lj <= y1 - y0; lj++) {
      if (lj === side && fromBehind) {
        rowBits[lk * row + side] = behindRows[bx * row + lk];
        continue;
      }
      const v = vBrick + lk * WH + lj * W;
      let bits;
      if (span === side) {
        // Booleans in bitwise operators compile to set-on-compare; a ?: would branch, and
        // noisy samples near the surface mispredict half the time.
        bits = (volume[v] > iso) | ((volume[v + 1] > iso) << 4) | ((volume[v + 2] > iso) << 8) |
          ((volume[v + 3] > iso) << 12) | ((volume[v + 4] > iso) << 16);
      } else {
        bits = 0;
        for (let s = 0; s <= span; s++) bits |= (volume[v + s] > iso) << (4 * s);
      }
      rowBits[lk * row + lj] = bits;
    }
  }
  aboveStamp[column] = bz;
  for (let lj = 0; lj <= y1 - y0; lj++) aboveRows[column * row + lj] = rowBits[lj];
  behindStamp[bx] = bz * nby + by;
  for (let lk = 0; lk <= z1 - z0; lk++) behindRows[bx * row + lk] = rowBits[lk * row];
  // (2) Cut cells: a cell is cut unless its 8 corners (nibbles s and s + 1) agree.
  const cellMask = (1 << (4 * span)) - 1;
  let low = 0; // cut bits of cell layers 0, 1: bit 16 (lk & 1) + 4 lj + li
  let high = 0; // ... of layers 2, 3
  for (let lk = 0; lk < z1 - z0; lk++) {
    for (let lj = 0; lj < y1 - y0; lj++) {
      const r = lk * row + lj;
      const word = rowBits[r] | (rowBits[r + 1] << 1) | (rowBits[r + row] << 2) | (rowBits[r + row + 1] << 3);
      cellWords[4 * lk + lj] = word;
      let any = word | (word >>> 1);
      any = (any | (any >>> 2)) & 0x11111;
      let all = word & (word >>> 1);
      all = all & (all >>> 2) & 0x11111;
      const cut = (any | (any >>> 4)) & ~(all & (all >>> 4)) & cellMask & 0x1111;
      const bits4 = (cut | (cut >>> 3) | (cut >>> 6) | (cut >>> 9)) & 0xF;
      if (lk < 2) low |= bits4 << (16 * lk + 4 * lj);
      else high |= bits4 << (16 * (lk - 2) + 4 * lj);
    }
  }
  buffers.cut[0] = low;
  buffers.cut[1] = high;
}
