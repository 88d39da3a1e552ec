// The Record control: the canvas as a WebM video while the user sweeps or orbits (MediaRecorder
// on canvas.captureStream); a second press stops it and saves the file.

import { download } from './screenshot.js';

/** The WebM types to try, best first. */
const TYPES = ['video/webm;codecs=vp9', 'video/webm;codecs=vp8', 'video/webm'];

/**
 * Wire `button` to record `canvas`; disabled, saying why, where the browser cannot.
 * @param {HTMLCanvasElement} canvas
 * @param {HTMLButtonElement} button
 * @param {() => string} name  the file name of a recording, asked when it stops
 * @param {number} [fps]  the most frames per second recorded (the canvas adds one only when it redraws)
 */
export function bindRecord(canvas, button, name, fps = 30) {
  const type = typeof MediaRecorder === 'undefined' ? null : TYPES.find((t) => MediaRecorder.isTypeSupported(t));
  if (!type || !canvas.captureStream) {
    button.disabled = true;
    button.title = 'This browser cannot record a canvas (no MediaRecorder for WebM).';
    return;
  }
  let recorder = null;
  const show = (on) => {
    button.setAttribute('aria-pressed', String(on));
    button.textContent = on ? 'Stop' : 'Record';
  };
  button.addEventListener('click', () => {
    if (recorder) { recorder.stop(); return; }
    const chunks = [];
    recorder = new MediaRecorder(canvas.captureStream(fps), { mimeType: type, videoBitsPerSecond: 8e6 });
    recorder.ondataavailable = (e) => { if (e.data.size) chunks.push(e.data); };
    recorder.onstop = () => {
      recorder = null;
      show(false);
      download(new Blob(chunks, { type: 'video/webm' }), name());
    };
    recorder.start(250);  // a chunk every 250 ms, so a long recording is not held in one piece
    show(true);
  });
}
