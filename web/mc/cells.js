// Marching cubes on the GPU: the volume as a texture, and the triangles of the cut cells the
// workers find (mc.js's extractCells) made from it by transform feedback.

import { CELL_BUCKETS, caseTable } from './mc.js';
import { CAPTURE_FS, CELL_ROW, cellTrianglesVs } from './cells.glsl.js';
import { capture } from '../gl/gpu-mesh.js';
import { compile } from '../gl/programs.js';
import { toSamples } from './volume.js';

/** Texture formats by the volume's sample type: exact, read with texelFetch (cells.glsl.js). */
const FORMATS = new Map([
  [Float32Array, { internal: 'R32F', format: 'RED', type: 'FLOAT', integer: false }],
  [Uint16Array, { internal: 'R16UI', format: 'RED_INTEGER', type: 'UNSIGNED_SHORT', integer: true }],
  [Uint8Array, { internal: 'R8UI', format: 'RED_INTEGER', type: 'UNSIGNED_BYTE', integer: true }],
]);

/** Whether the volume's samples go to the GPU as an integer texture (R16UI, R8UI). */
const integerSamples = (volume) => FORMATS.get(volume.data.constructor).integer;

/**
 * The volume's samples as a 3D texture in their own type (texel (i, j, k) = sample): R32F for a
 * Float32Array, R16UI for a Uint16Array, R8UI for a Uint8Array (all core WebGL2, 4, 2 or 1 bytes a
 * sample); or null where its dims pass MAX_3D_TEXTURE_SIZE or the GPU has no room for it (with a
 * console warning).
 * @param {{data: Float32Array|Uint16Array|Uint8Array, dims: number[]}} volume  C-order (z, y, x)
 *   samples, dims [W, H, D]
 */
export function volumeTexture(gl, volume) {
  if (!volume || !volume.data) return null;
  const [W, H, D] = volume.dims;
  const max = gl.getParameter(gl.MAX_3D_TEXTURE_SIZE);
  if (Math.max(W, H, D) > max) {
    console.warn(`the volume (${W}x${H}x${D}) is over this GPU's 3D texture size ${max}: surface vertices are placed on the CPU`);
    return null;
  }
  const f = FORMATS.get(volume.data.constructor);
  while (gl.getError() !== gl.NO_ERROR) { /* clear earlier errors */ }
  const t = gl.createTexture();
  gl.bindTexture(gl.TEXTURE_3D, t);
  gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
  gl.texImage3D(gl.TEXTURE_3D, 0, gl[f.internal], W, H, D, 0, gl[f.format], gl[f.type], volume.data);
  gl.texParameteri(gl.TEXTURE_3D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
  gl.texParameteri(gl.TEXTURE_3D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
  for (const w of [gl.TEXTURE_WRAP_S, gl.TEXTURE_WRAP_T, gl.TEXTURE_WRAP_R]) gl.texParameteri(gl.TEXTURE_3D, w, gl.CLAMP_TO_EDGE);
  if (gl.getError() !== gl.NO_ERROR) {
    console.warn('no room on the GPU for the volume texture: surface vertices are placed on the CPU');
    gl.deleteTexture(t);
    return null;
  }
  return t;
}

/**
 * The uniforms of volumeGlsl: the volume texture (unit 5), its frame, the isovalue in the units of
 * its stored samples (value = offset + scale * sample, web/page/loader.js; scale and offset default to
 * 1 and 0).
 */
export function bindVolumeUniforms(gl, u, texture, volume, iso) {
  gl.activeTexture(gl.TEXTURE5);
  gl.bindTexture(gl.TEXTURE_3D, texture);
  gl.uniform1i(u.uVolume, 5);
  gl.uniform3i(u.uVolDims, volume.dims[0], volume.dims[1], volume.dims[2]);
  gl.uniform3fv(u.uVolOrigin, volume.origin);
  gl.uniform3fv(u.uVolSpacing, volume.spacing);
  gl.uniform1f(u.uIso, toSamples(volume, iso));
}

/**
 * Isosurface triangles made on the GPU from cut cells (mc.js's extractCells, the viewer's default
 * where the volume fits a texture): the CPU only finds the cut cells; CELL_TRIANGLES_VS places the
 * vertices and normals from the volume texture, captured by transform feedback into a GpuMesh's
 * position and normal buffers as a triangle list (3 vertices a triangle, no index).
 */
export class CellTriangles {
  /**
   * @param {WebGL2RenderingContext} gl
   * @param {{data?: Float32Array|Uint16Array|Uint8Array, dims: number[], spacing: number[],
   *   origin: number[], scale?: number, offset?: number}} volume  its frame (world xyz), its samples'
   *   map to values, and its samples or none (then float32)
   * @param {WebGLTexture} texture  the volume's samples (volumeTexture)
   */
  constructor(gl, volume, texture) {
    const integer = volume.data ? integerSamples(volume) : false;
    this.gl = gl;
    this.volume = volume;
    this.texture = texture;
    this.prog = compile(gl, cellTrianglesVs(integer), CAPTURE_FS, ['vPos', 'vNormal']);
    this.caseEdges = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D, this.caseEdges);
    gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.R8UI, 16, 256, 0, gl.RED_INTEGER, gl.UNSIGNED_BYTE, caseTable.edges);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
    this.vao = gl.createVertexArray(); // no attributes: the vertices pull their cells from textures
    this.cellTex = gl.createTexture();
    this.codeTex = gl.createTexture();
    this.rows = 0; // rows the cell textures hold
    this.maxRows = gl.getParameter(gl.MAX_TEXTURE_SIZE);
    this.feedback = gl.createTransformFeedback();
  }

  /**
   * Make the triangles of `parts` at isovalue `iso` in `mesh` (its buffers 0 and 1, drawn as a
   * triangle list from then on).
   * @param {GpuMesh} mesh
   * @param {Array<{cells: Uint32Array, cases: Uint8Array, counts: ArrayLike<number>}>} parts  each
   *   extractCells' lists (cells counting this volume's samples), buckets of 1..5 triangles
   * @param {number} iso
   */
  fill(mesh, parts, iso) {
    const gl = this.gl;
    let cells = 0;
    let triangles = 0;
    for (const m of parts) {
      cells += m.cells.length;
      for (let t = 0; t < CELL_BUCKETS; t++) triangles += (t + 1) * m.counts[t];
    }
    // Each part from a row of its own: whole rows, then the rest of its last.
    const rows = parts.reduce((r, m) => r + Math.ceil(m.cells.length / CELL_ROW), 0);
    if (rows > this.maxRows) throw new RangeError(`${cells} cut cells are more than this GPU's textures hold`);
    if (rows > this.rows) {
      this.rows = Math.min(this.maxRows, Math.max(rows, Math.ceil(this.rows * 1.25), 1));
      for (const [tex, format] of [[this.cellTex, gl.R32UI], [this.codeTex, gl.R8UI]]) {
        gl.bindTexture(gl.TEXTURE_2D, tex);
        gl.texImage2D(gl.TEXTURE_2D, 0, format, CELL_ROW, this.rows, 0, gl.RED_INTEGER,
          format === gl.R32UI ? gl.UNSIGNED_INT : gl.UNSIGNED_BYTE, null);
        gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
        gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
      }
    }
    gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
    const draws = []; // [first cell, cells, triangles each]
    let row = 0;
    for (const m of parts) {
      const n = m.cells.length;
      const whole = Math.floor(n / CELL_ROW);
      for (const [tex, data, type] of [[this.cellTex, m.cells, gl.UNSIGNED_INT], [this.codeTex, m.cases, gl.UNSIGNED_BYTE]]) {
        gl.bindTexture(gl.TEXTURE_2D, tex);
        if (whole) gl.texSubImage2D(gl.TEXTURE_2D, 0, 0, row, CELL_ROW, whole, gl.RED_INTEGER, type, data, 0);
        if (n > whole * CELL_ROW) {
          gl.texSubImage2D(gl.TEXTURE_2D, 0, 0, row + whole, n - whole * CELL_ROW, 1, gl.RED_INTEGER, type, data, whole * CELL_ROW);
        }
      }
      let first = row * CELL_ROW;
      for (let t = 0; t < CELL_BUCKETS; t++) {
        if (m.counts[t] > 0) draws.push([first, m.counts[t], t + 1]);
        first += m.counts[t];
      }
      row += Math.ceil(n / CELL_ROW);
    }
    const [positions, normals] = mesh.triangleList(triangles);
    if (triangles === 0) return;
    const { program, u } = this.prog;
    gl.useProgram(program);
    bindVolumeUniforms(gl, u, this.texture, this.volume, iso);
    [[this.caseEdges, u.uCaseEdges], [this.cellTex, u.uCells], [this.codeTex, u.uCodes]].forEach(([tex, at], k) => {
      gl.activeTexture(gl.TEXTURE6 + k);
      gl.bindTexture(gl.TEXTURE_2D, tex);
      gl.uniform1i(at, 6 + k);
    });
    gl.bindVertexArray(this.vao);
    capture(gl, this.feedback, [positions, normals], () => {
      for (const [first, count, t] of draws) {
        gl.uniform1i(u.uFirst, first);
        gl.uniform1i(u.uTriangles, t);
        gl.drawArrays(gl.POINTS, 0, 3 * t * count);
      }
    });
    gl.bindVertexArray(null);
  }
}
