// The viewer inside another page's frame (the notebook widget, web/page/widget.js): the messages
// between the two, and the viewer's end of them. Opened as index.html?embed=1.
//
// frame -> host  {type: READY}                       the page is listening; send the data
// host -> frame  {type: DATA, grid, volume, isovalue} grid.exr and the volume .npy (ArrayBuffers),
//                                                     the isovalue to show first (null: the page's)
// both ways      {type: ISOVALUE, value}              the isovalue shown: set by the host, or by
//                                                     the page's slider or sweep

import { decodeJobData } from './loader.js';

export const READY = 'illumgrid:ready';
export const DATA = 'illumgrid:data';
export const ISOVALUE = 'illumgrid:isovalue';

/**
 * The viewer's end of the frame's messages, or null when the page is not embedded (no ?embed).
 * @returns {null | {receive(): Promise<object>, isovalue: number|null, report(c: number): void,
 *   listen(onIsovalue: (c: number) => void): void}}  `receive` resolves with the viewer's data
 *   (loader.js decodeJobData) once the host sent it; `isovalue` is then the host's first one
 */
export function embedding(loc = window.location) {
  if (!new URLSearchParams(loc.search).has('embed') || window.parent === window) return null;
  const host = window.parent;
  const fromHost = (handler) => window.addEventListener('message', (e) => {
    if (e.source === host && e.data && typeof e.data === 'object') handler(e.data);
  });
  const embed = {
    isovalue: null,
    receive() {
      return new Promise((resolve, reject) => {
        fromHost((m) => {
          if (m.type !== DATA) return;
          embed.isovalue = Number.isFinite(m.isovalue) ? m.isovalue : null;
          decodeJobData(m.grid, m.volume).then(resolve, reject);
        });
        host.postMessage({ type: READY }, '*');
      });
    },
    report(c) { host.postMessage({ type: ISOVALUE, value: c }, '*'); },
    listen(onIsovalue) { fromHost((m) => { if (m.type === ISOVALUE && Number.isFinite(m.value)) onIsovalue(m.value); }); },
  };
  return embed;
}
