/**
 * The fixed tables of marching cubes (web/mc/mc.js): the brick size of the min/max index, the errors
 * both engines raise, the cube's edge geometry and the case table derived from it, and the
 * relabelled lookups the extraction reads per cell. No hand-typed 256 x 16 table: everything is
 * derived once, at import, from the cube's corners and faces.
 */

/** Cells per brick side in the min/max index. */
export const BRICK = 4;

/** Raised when a volume's buffer, dims, spacing or index do not fit together. */
export class VolumeShapeError extends Error {
  constructor(message) {
    super(message);
    this.name = 'VolumeShapeError';
  }
}

/** Raised when a volume holds samples no isosurface can pass between (NaN or infinite). */
export class VolumeValueError extends Error {
  constructor(message) {
    super(message);
    this.name = 'VolumeValueError';
  }
}

// ---------------------------------------------------------------------------------------------
// The case table, derived once from the cube's geometry (no hand-typed 256 x 16 table).
// Corner c of a cell sits at offset (c & 1, (c >> 1) & 1, (c >> 2) & 1) in (i, j, k).
// Edge e = 4 * axis + n runs from its owner corner (the one with the smaller coordinate) along
// `axis` (0 = x, 1 = y, 2 = z). A cell's case code has bit c set when corner c is inside (f > iso).

const EDGE_AXIS = new Uint8Array(12);
const EDGE_OWNER = new Uint8Array(12); // owner corner of each edge

(function defineEdges() {
  let e = 0;
  for (let axis = 0; axis < 3; axis++) {
    for (let c = 0; c < 8; c++) {
      if (((c >> axis) & 1) === 0) {
        EDGE_AXIS[e] = axis;
        EDGE_OWNER[e] = c;
        e++;
      }
    }
  }
})();

export { EDGE_AXIS, EDGE_OWNER };

function edgeBetween(a, b) {
  const owner = Math.min(a, b);
  const axis = Math.log2(Math.abs(a - b));
  for (let e = 0; e < 12; e++) if (EDGE_OWNER[e] === owner && EDGE_AXIS[e] === axis) return e;
  throw new Error(`corners ${a} and ${b} share no edge`);
}

/** The 6 faces, each as its 4 corners counter-clockwise seen from outside the cube. */
function cubeFaces() {
  const faces = [];
  for (let axis = 0; axis < 3; axis++) {
    const u = (axis + 1) % 3;
    const v = (axis + 2) % 3; // u x v = +axis
    for (const side of [0, 1]) {
      const uv = side === 1 ? [[0, 0], [1, 0], [1, 1], [0, 1]] : [[0, 0], [0, 1], [1, 1], [1, 0]];
      faces.push(uv.map(([a, b]) => (side << axis) | (a << u) | (b << v)));
    }
  }
  return faces;
}

/** Bit mask of the cube faces (2 * axis + side) edge e lies on. */
function edgeFaces(e) {
  const c = EDGE_OWNER[e];
  let mask = 0;
  for (let axis = 0; axis < 3; axis++) {
    if (axis !== EDGE_AXIS[e]) mask |= 1 << (2 * axis + ((c >> axis) & 1));
  }
  return mask;
}

/**
 * The loop vertex to fan from: the first whose fan has no triangle lying in a cube face. A loop
 * through all four cut edges of an ambiguous face would otherwise put a triangle in that face,
 * and the neighbour's twin triangle would make its edges non-manifold.
 */
function fanApex(loop) {
  const n = loop.length;
  for (let apex = 0; apex < n; apex++) {
    let flat = false;
    for (let t = 1; t + 1 < n; t++) {
      const a = loop[apex];
      const b = loop[(apex + t) % n];
      const c = loop[(apex + t + 1) % n];
      if (edgeFaces(a) & edgeFaces(b) & edgeFaces(c)) flat = true;
    }
    if (!flat) return apex;
  }
  throw new Error(`no fan of loop ${loop} keeps its triangles off the cube's faces`);
}

/**
 * Triangles of every case. On each face, seen from outside the cube, the surface's boundary runs
 * from an edge where the counter-clockwise walk round the face enters the inside to the next edge
 * where it leaves: that keeps the inside corners on its right, the boundary orientation of a
 * surface whose normal points out of `f > iso`, and on ambiguous faces it cuts off each inside
 * corner. The face segments chain into loops round the cube; each loop is fanned into triangles.
 */
function buildCaseTable() {
  const faces = cubeFaces();
  const counts = new Uint8Array(256);
  const edges = new Uint8Array(256 * 16);
  for (let code = 0; code < 256; code++) {
    const next = new Int8Array(12).fill(-1);
    for (const corners of faces) {
      const inside = corners.map((c) => (code >> c) & 1);
      for (let k = 0; k < 4; k++) {
        if (!(!inside[k] && inside[(k + 1) % 4])) continue;
        for (let ahead = 1; ahead < 4; ahead++) {
          const j = (k + ahead) % 4;
          if (inside[j] && !inside[(j + 1) % 4]) {
            next[edgeBetween(corners[k], corners[(k + 1) % 4])] = edgeBetween(corners[j], corners[(j + 1) % 4]);
            break;
          }
        }
      }
    }
    const seen = new Uint8Array(12);
    let n = 0;
    for (let start = 0; start < 12; start++) {
      if (next[start] < 0 || seen[start]) continue;
      const loop = [];
      for (let e = start; !seen[e]; e = next[e]) {
        seen[e] = 1;
        loop.push(e);
      }
      const apex = fanApex(loop);
      for (let t = 1; t + 1 < loop.length; t++) {
        edges[code * 16 + 3 * n] = loop[apex];
        edges[code * 16 + 3 * n + 1] = loop[(apex + t) % loop.length];
        edges[code * 16 + 3 * n + 2] = loop[(apex + t + 1) % loop.length];
        n++;
      }
    }
    counts[code] = n;
  }
  return { counts, edges };
}

const CASES = buildCaseTable();

/** Triangle count and edge triples of each case code (read-only; for tests and tools). */
export const caseTable = CASES;

// ---------------------------------------------------------------------------------------------
// Lookups in the "nibble" corner order of the sign words (brick-index.js's brickCutCells): sample
// x0 + s of row (j, k) at bit 4 s of a row word, and the OR of the words of rows (j, k), (j + 1, k),
// (j, k + 1), (j + 1, k + 1) shifted by 0, 1, 2, 3 puts the 8 corners of cell x0 + s in byte s:
// `(word >>> 4 s) & 255` is the cell's code in the order p = 4 dx + dy + 2 dz, relabelled here once.

// Nibble order p = 4 dx + dy + 2 dz to the table's corner order c = dx + 2 dy + 4 dz.
const NIBBLE_CORNER = new Uint8Array(8);
for (let c = 0; c < 8; c++) NIBBLE_CORNER[4 * (c & 1) + ((c >> 1) & 1) + 2 * ((c >> 2) & 1)] = c;
/** For a nibble-order code, the table's code. */
const TABLE_CODE = new Uint8Array(256);
for (let p = 0; p < 256; p++) {
  for (let b = 0; b < 8; b++) if ((p >> b) & 1) TABLE_CODE[p] |= 1 << NIBBLE_CORNER[b];
}

export { TABLE_CODE };
