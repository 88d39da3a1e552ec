// The notebook widget's module (anywidget: the default export's render({model, el})): the
// viewer's own page, index.html?embed=1, in a frame beside this module, handed the model's grid
// file and volume; the model's `isovalue` and the page's slider follow each other (embed.js).
//
// Model (illumgrid/widget.py ViewerWidget): grid, volume (bytes: DataView, ArrayBuffer or typed
// array), isovalue (number or null), height (CSS pixels).

import { DATA, ISOVALUE, READY } from './embed.js';

/** A copy of a binary trait's bytes as an ArrayBuffer of its own, to transfer to the frame. */
function ownBuffer(value) {
  if (value instanceof ArrayBuffer) return value.slice(0);
  if (ArrayBuffer.isView(value)) return value.buffer.slice(value.byteOffset, value.byteOffset + value.byteLength);
  throw new TypeError(`expected bytes, got ${Object.prototype.toString.call(value)}`);
}

function render({ model, el }) {
  const frame = document.createElement('iframe');
  const src = new URL('../index.html', import.meta.url);
  src.searchParams.set('embed', '1');
  frame.src = src.href;
  frame.title = 'illumgrid viewer';
  frame.style.cssText = `width: 100%; height: ${model.get('height')}px; border: 0; display: block;`;
  el.appendChild(frame);

  let shown = null;  // the isovalue the page shows, as it last said or was last told
  const post = (message, transfer = []) => frame.contentWindow?.postMessage(message, src.origin, transfer);
  const onMessage = (e) => {
    if (e.source !== frame.contentWindow || e.origin !== src.origin || !e.data) return;
    if (e.data.type === READY) {
      const grid = ownBuffer(model.get('grid'));
      const volume = ownBuffer(model.get('volume'));
      post({ type: DATA, grid, volume, isovalue: model.get('isovalue') ?? null }, [grid, volume]);
    } else if (e.data.type === ISOVALUE && Number.isFinite(e.data.value)) {
      shown = e.data.value;
      if (shown === model.get('isovalue')) return;
      model.set('isovalue', shown);
      model.save_changes();
    }
  };
  window.addEventListener('message', onMessage);
  const onIsovalue = () => {
    const c = model.get('isovalue');
    if (!Number.isFinite(c) || c === shown) return;  // the page's own report coming back
    shown = c;
    post({ type: ISOVALUE, value: c });
  };
  const onHeight = () => { frame.style.height = `${model.get('height')}px`; };
  model.on('change:isovalue', onIsovalue);
  model.on('change:height', onHeight);
  return () => {
    window.removeEventListener('message', onMessage);
    model.off('change:isovalue', onIsovalue);
    model.off('change:height', onHeight);
  };
}

export default { render };
