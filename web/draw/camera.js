// The viewer's camera: an orbit about the box's centre in the scene's frame (world xyz).

import { add, cross, length, normalize, scale, sub } from '../gl/math.js';

/**
 * Orbit camera about a target in the scene's frame: starts at the open front of the box looking
 * along +depth, `up` the scene's up axis.
 */
export class OrbitCamera {
  constructor(bounds, up, depth) {
    this.up = up;
    this.forward0 = depth;
    this.right0 = cross(depth, up);
    this.bounds = bounds;
    this.fovy = (40 * Math.PI) / 180;
    this.reset();
  }
  reset() {
    const { lo, hi } = this.bounds;
    this.target = scale(add(lo, hi), 0.5);
    const size = sub(hi, lo);
    const radius = 0.5 * length(size);
    this.distance = (radius / Math.sin(this.fovy / 2)) * 0.95;
    this.azimuth = 0;
    this.elevation = 0.12;
  }
  /** Unit vector from the target toward the eye. */
  direction() {
    const ce = Math.cos(this.elevation);
    const back = scale(this.forward0, -ce * Math.cos(this.azimuth));
    const side = scale(this.right0, ce * Math.sin(this.azimuth));
    return normalize(add(add(back, side), scale(this.up, Math.sin(this.elevation))));
  }
  get eye() { return add(this.target, scale(this.direction(), this.distance)); }
  basis() {
    const f = scale(this.direction(), -1);
    const r = normalize(cross(f, this.up));
    return { forward: f, right: r, up: cross(r, f) };
  }
  orbit(dAzimuth, dElevation) {
    this.azimuth += dAzimuth;
    this.elevation = Math.min(Math.max(this.elevation + dElevation, -1.5), 1.5);
  }
  zoom(factor) { this.distance *= factor; }
  pan(dx, dy) {
    const { right, up } = this.basis();
    const s = this.distance * Math.tan(this.fovy / 2) * 2;
    this.target = add(this.target, add(scale(right, -dx * s), scale(up, dy * s)));
  }
  view() { return { eye: this.eye, target: this.target, up: this.basis().up, fovy: this.fovy }; }
}
