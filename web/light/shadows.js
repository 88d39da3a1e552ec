// Live area-light shadows: six depth faces (a cube map laid out in a 2D texture array, storing
// distance / far) for each of up to MAX_LIGHT_POINTS points on the light, drawn a few points per
// frame after each new surface. World xyz.

import { MAX_LIGHT_POINTS } from './shade.glsl.js';
import { SHADOW_FS, SHADOW_VS } from './passes.glsl.js';
import { compile } from '../gl/programs.js';

export class ShadowMaps {
  /**
   * @param {WebGL2RenderingContext} gl
   * @param {number} size  texels along a face's side
   * @param {number} far   world distance past everything drawn (depths are stored over it)
   */
  constructor(gl, size, far) {
    this.gl = gl;
    this.size = size;
    this.far = far;
    this.near = 1e-3 * far;
    this.prog = compile(gl, SHADOW_VS, SHADOW_FS);
    this.texture = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D_ARRAY, this.texture);
    gl.texStorage3D(gl.TEXTURE_2D_ARRAY, 1, gl.DEPTH_COMPONENT32F, size, size, MAX_LIGHT_POINTS * 6);
    gl.texParameteri(gl.TEXTURE_2D_ARRAY, gl.TEXTURE_MIN_FILTER, gl.LINEAR);
    gl.texParameteri(gl.TEXTURE_2D_ARRAY, gl.TEXTURE_MAG_FILTER, gl.LINEAR);
    gl.texParameteri(gl.TEXTURE_2D_ARRAY, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
    gl.texParameteri(gl.TEXTURE_2D_ARRAY, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
    gl.texParameteri(gl.TEXTURE_2D_ARRAY, gl.TEXTURE_COMPARE_MODE, gl.COMPARE_REF_TO_TEXTURE);
    gl.texParameteri(gl.TEXTURE_2D_ARRAY, gl.TEXTURE_COMPARE_FUNC, gl.LEQUAL);
    this.fbo = gl.createFramebuffer();
  }

  /** Draw the six faces of light points [from, to) of `points` (world xyz) with `mesh` as occluder. */
  draw(mesh, points, from, to) {
    const gl = this.gl;
    const { program, u } = this.prog;
    gl.useProgram(program);
    gl.bindFramebuffer(gl.FRAMEBUFFER, this.fbo);
    gl.drawBuffers([gl.NONE]);
    gl.readBuffer(gl.NONE);
    gl.viewport(0, 0, this.size, this.size);
    gl.enable(gl.DEPTH_TEST);
    gl.disable(gl.CULL_FACE);
    gl.disable(gl.BLEND);
    gl.uniform1f(u.uNear, this.near);
    gl.uniform1f(u.uFar, this.far);
    for (let l = from; l < to; l++) {
      gl.uniform3fv(u.uLightPos, points[l]);
      for (let face = 0; face < 6; face++) {
        gl.framebufferTextureLayer(gl.FRAMEBUFFER, gl.DEPTH_ATTACHMENT, this.texture, 0, l * 6 + face);
        gl.clearDepth(1);
        gl.clear(gl.DEPTH_BUFFER_BIT);
        gl.uniform1i(u.uAxis, face >> 1);
        gl.uniform1f(u.uSign, face & 1 ? -1 : 1);
        mesh.draw();
      }
    }
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
  }

  /**
   * The uniforms of SHADE_GLSL (texture unit 0): the light (readScene's), the first `ready` of
   * `points` (those whose faces are drawn) and these maps.
   */
  bind(u, light, points, ready) {
    const gl = this.gl;
    gl.activeTexture(gl.TEXTURE0);
    gl.bindTexture(gl.TEXTURE_2D_ARRAY, this.texture);
    gl.uniform1i(u.uShadow, 0);
    gl.uniform1i(u.uLightCount, ready);
    const pts = new Float32Array(MAX_LIGHT_POINTS * 3);
    pts.set(points.flat());
    gl.uniform3fv(u.uLightPts, pts);
    gl.uniform3fv(u.uLightN, light.normal);
    gl.uniform3fv(u.uLe, light.radiance);
    gl.uniform1f(u.uLightArea, light.area);
    gl.uniform1f(u.uShadowFar, this.far);
    gl.uniform1f(u.uShadowTexel, 2 / this.size);
  }
}
