// Meshes in GPU buffers, and transform feedback into them (the GPU's own output read back).

/**
 * Run `draw()` (point draws of a program whose varyings are captured) with transform feedback
 * `feedback` writing varying i into `outputs[i]`, nothing rasterised; unbinds all after.
 */
export function capture(gl, feedback, outputs, draw) {
  gl.bindTransformFeedback(gl.TRANSFORM_FEEDBACK, feedback);
  outputs.forEach((buffer, i) => gl.bindBufferBase(gl.TRANSFORM_FEEDBACK_BUFFER, i, buffer));
  gl.enable(gl.RASTERIZER_DISCARD);
  gl.beginTransformFeedback(gl.POINTS);
  draw();
  gl.endTransformFeedback();
  gl.disable(gl.RASTERIZER_DISCARD);
  outputs.forEach((_, i) => gl.bindBufferBase(gl.TRANSFORM_FEEDBACK_BUFFER, i, null));
  gl.bindTransformFeedback(gl.TRANSFORM_FEEDBACK, null);
}

/** A buffer's first `length` floats, read back from the GPU. */
export function readFloats(gl, buffer, length) {
  const out = new Float32Array(length);
  gl.bindBuffer(gl.COPY_READ_BUFFER, buffer);
  gl.getBufferSubData(gl.COPY_READ_BUFFER, 0, out);
  gl.bindBuffer(gl.COPY_READ_BUFFER, null);
  return out;
}

/** A mesh in GPU buffers: attributes 0 position, 1 normal, 2 colour, 3 albedo; Uint32 indices. */
export class GpuMesh {
  constructor(gl) {
    this.gl = gl;
    this.vao = gl.createVertexArray();
    this.buffers = [];
    this.ibo = gl.createBuffer();
    this.count = 0;
  }
  attribute(slot, data, usage) {
    const gl = this.gl;
    gl.bindVertexArray(this.vao);
    if (!this.buffers[slot]) this.buffers[slot] = gl.createBuffer();
    gl.bindBuffer(gl.ARRAY_BUFFER, this.buffers[slot]);
    gl.bufferData(gl.ARRAY_BUFFER, data, usage ?? gl.STATIC_DRAW);
    gl.enableVertexAttribArray(slot);
    gl.vertexAttribPointer(slot, 3, gl.FLOAT, false, 0, 0);
    gl.bindVertexArray(null);
  }
  indices(data) {
    const gl = this.gl;
    gl.bindVertexArray(this.vao);
    gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, this.ibo);
    gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, data, gl.STATIC_DRAW);
    gl.bindVertexArray(null);
    this.count = data.length;
  }
  /**
   * A mesh in parts, each part's indices counting its own vertices (as slab workers send them):
   * positions and normals (attributes 0, 1) and indices. All parts go into one buffer per
   * attribute with bufferSubData (no merge copy; the buffers are reused while the mesh fits),
   * and each part is drawn with its attributes offset to its first vertex.
   */
  setParts(parts) {
    const gl = this.gl;
    this.listCount = 0;
    const attributes = [[0, 'positions', 3], [1, 'normals', 3]];
    let nv = 0;
    let ni = 0;
    for (const m of parts) {
      nv += m.vertexCount ?? m.positions.length / 3;
      ni += m.indices.length;
    }
    const cap = this.partCapacity || (this.partCapacity = { i: 0 }); // bytes, per buffer slot
    gl.bindVertexArray(null);
    for (const [slot, , size] of attributes) {
      if (!this.buffers[slot]) this.buffers[slot] = gl.createBuffer();
      if (4 * size * nv > (cap[slot] ?? 0)) {
        cap[slot] = Math.ceil(4 * size * nv * 1.25);
        gl.bindBuffer(gl.ARRAY_BUFFER, this.buffers[slot]);
        gl.bufferData(gl.ARRAY_BUFFER, cap[slot], gl.STATIC_DRAW);
      }
    }
    gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, this.ibo);
    if (4 * ni > cap.i) {
      cap.i = Math.ceil(4 * ni * 1.25);
      gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, cap.i, gl.STATIC_DRAW);
    }
    this.vaos = this.vaos || [];
    this.draws = [];
    let v0 = 0;
    let i0 = 0;
    parts.forEach((m, p) => {
      gl.bufferSubData(gl.ELEMENT_ARRAY_BUFFER, 4 * i0, m.indices);
      if (!this.vaos[p]) this.vaos[p] = gl.createVertexArray();
      gl.bindVertexArray(this.vaos[p]);
      gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, this.ibo);
      for (const [slot, name, size] of attributes) {
        gl.bindBuffer(gl.ARRAY_BUFFER, this.buffers[slot]);
        gl.bufferSubData(gl.ARRAY_BUFFER, 4 * size * v0, m[name]);
        gl.enableVertexAttribArray(slot);
        gl.vertexAttribPointer(slot, size, gl.FLOAT, false, 0, 4 * size * v0);
      }
      gl.bindVertexArray(null);
      gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, this.ibo);
      this.draws.push([this.vaos[p], m.indices.length, 4 * i0, v0]);
      v0 += m.vertexCount ?? m.positions.length / 3;
      i0 += m.indices.length;
    });
    this.count = ni;
  }
  /**
   * Make this a non-indexed triangle list of `triangles` triangles, its positions and normals
   * (attributes 0, 1) to be written by the GPU (CellTriangles); returns those two buffers.
   */
  triangleList(triangles) {
    const gl = this.gl;
    const bytes = 36 * triangles;
    const cap = this.partCapacity || (this.partCapacity = { i: 0 });
    for (const slot of [0, 1]) {
      if (!this.buffers[slot]) this.buffers[slot] = gl.createBuffer();
      if (bytes > (cap[slot] ?? 0)) {
        cap[slot] = Math.ceil(bytes * 1.25);
        gl.bindBuffer(gl.ARRAY_BUFFER, this.buffers[slot]);
        gl.bufferData(gl.ARRAY_BUFFER, cap[slot], gl.DYNAMIC_COPY);
      }
    }
    if (!this.listVao) {
      this.listVao = gl.createVertexArray();
      gl.bindVertexArray(this.listVao);
      for (const slot of [0, 1]) {
        gl.bindBuffer(gl.ARRAY_BUFFER, this.buffers[slot]);
        gl.enableVertexAttribArray(slot);
        gl.vertexAttribPointer(slot, 3, gl.FLOAT, false, 0, 0);
      }
      gl.bindVertexArray(null);
    }
    gl.bindBuffer(gl.ARRAY_BUFFER, null);
    this.listCount = 3 * triangles;
    this.count = 0;
    this.draws = [];
    return [this.buffers[0], this.buffers[1]];
  }

  /**
   * Read attribute `slot` (vec4 per vertex) from `buffer`, its vertex 0 at `firstVertex` (each
   * part offset to its own first vertex), or stop reading it where `buffer` is null.
   */
  perVertex(slot, buffer, firstVertex = 0) {
    const gl = this.gl;
    const vaos = this.listCount ? [[this.listVao, 0]] : this.draws ? this.draws.map((d) => [d[0], d[3]]) : [[this.vao, 0]];
    for (const [vao, v0] of vaos) {
      gl.bindVertexArray(vao);
      if (buffer) {
        gl.bindBuffer(gl.ARRAY_BUFFER, buffer);
        gl.enableVertexAttribArray(slot);
        gl.vertexAttribPointer(slot, 4, gl.FLOAT, false, 16, 16 * (firstVertex + v0));
      } else {
        gl.disableVertexAttribArray(slot);
      }
    }
    gl.bindVertexArray(null);
    gl.bindBuffer(gl.ARRAY_BUFFER, null);
  }

  /** A triangle list's positions and normals read back from the GPU (n*9 floats each). */
  readTriangleList() {
    const [positions, normals] = [0, 1].map((slot) => readFloats(this.gl, this.buffers[slot], 3 * (this.listCount || 0)));
    return { positions, normals };
  }

  draw() {
    const gl = this.gl;
    if (this.listCount) {
      gl.bindVertexArray(this.listVao);
      gl.drawArrays(gl.TRIANGLES, 0, this.listCount);
      gl.bindVertexArray(null);
      return;
    }
    if (!this.count) return;
    for (const [vao, count, offset] of this.draws || [[this.vao, this.count, 0]]) {
      if (!count) continue;
      gl.bindVertexArray(vao);
      gl.drawElements(gl.TRIANGLES, count, gl.UNSIGNED_INT, offset);
    }
    gl.bindVertexArray(null);
  }
}

/**
 * Shade world points (one per pixel of a float target, so EXT_color_buffer_float is needed)
 * `passes` times with a PROBE_VS program; `bind(gl, uniforms, pass)` sets it up (the program is
 * in use), `take(rgba)` reads each pass.
 */
export function probePoints(gl, prog, positions, normals, passes, bind, take) {
  const n = positions.length / 3;
  const width = Math.max(1, Math.min(n, 1024));
  const height = Math.max(1, Math.ceil(n / width));
  const tex = gl.createTexture();
  gl.bindTexture(gl.TEXTURE_2D, tex);
  gl.texStorage2D(gl.TEXTURE_2D, 1, gl.RGBA32F, width, height);
  const fbo = gl.createFramebuffer();
  const mesh = new GpuMesh(gl);
  mesh.attribute(0, positions);
  mesh.attribute(1, normals);
  const rgba = new Float32Array(width * height * 4);
  for (let k = 0; k < passes; k++) {
    gl.useProgram(prog.program);
    bind(gl, prog.u, k);
    gl.bindFramebuffer(gl.FRAMEBUFFER, fbo);
    gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, tex, 0);
    gl.drawBuffers([gl.COLOR_ATTACHMENT0]);
    gl.viewport(0, 0, width, height);
    gl.clearBufferfv(gl.COLOR, 0, [0, 0, 0, 0]);
    gl.disable(gl.DEPTH_TEST);
    gl.disable(gl.BLEND);
    gl.useProgram(prog.program);
    gl.uniform2f(prog.u.uTarget, width, height);
    gl.bindVertexArray(mesh.vao);
    gl.drawArrays(gl.POINTS, 0, n);
    gl.bindVertexArray(null);
    gl.readPixels(0, 0, width, height, gl.RGBA, gl.FLOAT, rgba);
    take(rgba);
  }
  gl.bindFramebuffer(gl.FRAMEBUFFER, null);
  gl.deleteFramebuffer(fbo);
  gl.deleteTexture(tex);
  for (const b of mesh.buffers) if (b) gl.deleteBuffer(b);
  gl.deleteBuffer(mesh.ibo);
  gl.deleteVertexArray(mesh.vao);
}
