// Builds the at-rest tracer's BVH (bvh.js) off the main thread, so a big mesh's build does not
// hold up input: {id, positions, normals, indices} in, {id, flat, ms} out.

import { flattenBvh } from './bvh.js';

self.onmessage = (e) => {
  const { id, positions, normals, indices } = e.data;
  const t0 = performance.now();
  const flat = flattenBvh(positions, normals, indices);
  const ms = performance.now() - t0;
  self.postMessage({ id, flat, ms }, [flat.nodes.data.buffer, flat.corners.data.buffer, flat.normals.data.buffer, flat.order.buffer]);
};
