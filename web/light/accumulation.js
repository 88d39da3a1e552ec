// The resting view's running mean: frames of fresh light sets averaged in linear radiance in
// float targets (progressive refinement), shown through the tone curve by a full-screen pass.

import { ACCUMULATE_FS, PRESENT_FS, QUAD_VS } from './passes.glsl.js';
import { compile } from '../gl/programs.js';

/** The canvas colour where nothing is drawn (linear). */
export const BACKGROUND = [0.06, 0.06, 0.07];

/** Radical inverse in base b: the Halton sequence for sub-pixel jitter. */
export function halton(i, b) {
  let f = 1;
  let r = 0;
  for (; i > 0; i = Math.floor(i / b)) { f /= b; r += f * (i % b); }
  return r;
}

export class Accumulation {
  /** @param {WebGL2RenderingContext} gl  with EXT_color_buffer_float */
  constructor(gl) {
    this.gl = gl;
    this.accumulateProg = compile(gl, QUAD_VS, ACCUMULATE_FS);
    this.presentProg = compile(gl, QUAD_VS, PRESENT_FS);
    this.quadVao = gl.createVertexArray();
    this.targets = null;  // {width, height, textures, fbos, depth, current}: web/draw/frame.js reads them
  }

  /** Float colour targets of `width` x `height`: one frame (with depth) and two running means,
   * made anew (nothing averaged) where the size changed. */
  ensure(width, height) {
    const gl = this.gl;
    if (this.targets && this.targets.width === width && this.targets.height === height) return this.targets;
    if (this.targets) {
      for (const t of this.targets.textures) gl.deleteTexture(t);
      for (const f of this.targets.fbos) gl.deleteFramebuffer(f);
      gl.deleteRenderbuffer(this.targets.depth);
    }
    const texture = (format) => {
      const t = gl.createTexture();
      gl.bindTexture(gl.TEXTURE_2D, t);
      gl.texStorage2D(gl.TEXTURE_2D, 1, format, width, height);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
      return t;
    };
    const textures = [texture(gl.RGBA16F), texture(gl.RGBA32F), texture(gl.RGBA32F)];
    const depth = gl.createRenderbuffer();
    gl.bindRenderbuffer(gl.RENDERBUFFER, depth);
    gl.renderbufferStorage(gl.RENDERBUFFER, gl.DEPTH_COMPONENT24, width, height);
    const fbos = textures.map((t, i) => {
      const f = gl.createFramebuffer();
      gl.bindFramebuffer(gl.FRAMEBUFFER, f);
      gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, t, 0);
      if (i === 0) gl.framebufferRenderbuffer(gl.FRAMEBUFFER, gl.DEPTH_ATTACHMENT, gl.RENDERBUFFER, depth);
      return f;
    });
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    this.targets = { width, height, textures, fbos, depth, current: 1 };
    return this.targets;
  }

  /** Fold the frame in target 0 into the running mean with weight `weight` (1 / frames so far). */
  accumulate(weight) {
    const t = this.targets;
    const next = 3 - t.current;
    this.#fullScreen(this.accumulateProg, t.fbos[next], (gl, u) => {
      gl.activeTexture(gl.TEXTURE0);
      gl.bindTexture(gl.TEXTURE_2D, t.textures[0]);
      gl.uniform1i(u.uFrame, 0);
      gl.activeTexture(gl.TEXTURE1);
      gl.bindTexture(gl.TEXTURE_2D, t.textures[t.current]);
      gl.uniform1i(u.uPrev, 1);
      gl.uniform1f(u.uWeight, weight);
    });
    t.current = next;
  }

  /** Show the running mean on the canvas: tone mapped with `exposure`, or as it is (`tone` false). */
  present(tone, exposure) {
    const t = this.targets;
    if (!t) return;
    this.#fullScreen(this.presentProg, null, (gl, u) => {
      gl.activeTexture(gl.TEXTURE0);
      gl.bindTexture(gl.TEXTURE_2D, t.textures[t.current]);
      gl.uniform1i(u.uAccum, 0);
      gl.uniform1i(u.uTone, tone ? 1 : 0);
      gl.uniform1f(u.uExposure, exposure);
      gl.uniform3fv(u.uBackground, BACKGROUND);
    });
  }

  #fullScreen(prog, fbo, bind) {
    const gl = this.gl;
    gl.bindFramebuffer(gl.FRAMEBUFFER, fbo);
    gl.viewport(0, 0, this.targets.width, this.targets.height);
    gl.disable(gl.DEPTH_TEST);
    gl.disable(gl.BLEND);
    gl.useProgram(prog.program);
    bind(gl, prog.u);
    gl.bindVertexArray(this.quadVao);
    gl.drawArrays(gl.TRIANGLES, 0, 3);
    gl.bindVertexArray(null);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
  }
}
