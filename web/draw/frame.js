// The resting view read back as linear radiance, before exposure and tone mapping.

/**
 * The renderer's running mean of frames (its float accumulation target), rows top to bottom.
 * @param {import('./render.js').Renderer} renderer
 * @returns {{width: number, height: number, frames: number, exposure: number,
 *   rgb: Float32Array, coverage: Float32Array}} rgb: width*height*3 linear RGB radiance,
 *   W/(sr m^2), times coverage (0 where nothing is drawn); coverage: width*height, the fraction
 *   of the averaged frames that drew a surface there; frames: how many were averaged; exposure:
 *   the factor the page multiplies radiance by before its tone curve
 */
export function readFrame(renderer) {
  const { gl, targets: t } = renderer;
  if (!renderer.floatTargets || !t) throw new Error('no frame to read: float render targets are missing or nothing is drawn yet');
  const { width, height } = t;
  const rgba = new Float32Array(width * height * 4);
  gl.bindFramebuffer(gl.FRAMEBUFFER, t.fbos[t.current]);
  gl.readPixels(0, 0, width, height, gl.RGBA, gl.FLOAT, rgba);
  gl.bindFramebuffer(gl.FRAMEBUFFER, null);
  const rgb = new Float32Array(width * height * 3);
  const coverage = new Float32Array(width * height);
  for (let y = 0; y < height; y++) {
    const src = (height - 1 - y) * width;  // GL's rows run bottom to top
    for (let x = 0; x < width; x++) {
      const i = src + x;
      const o = y * width + x;
      rgb[3 * o] = rgba[4 * i];
      rgb[3 * o + 1] = rgba[4 * i + 1];
      rgb[3 * o + 2] = rgba[4 * i + 2];
      coverage[o] = rgba[4 * i + 3];
    }
  }
  return { width, height, frames: renderer.frames, exposure: renderer.settings.exposure, rgb, coverage };
}
