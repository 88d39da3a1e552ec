// The viewer's screenshot: the canvas as a PNG named for, and carrying, its isovalue and mode.

import { withTextChunks } from '../formats/png.js';

/** File name of a screenshot: `illumgrid-[{job}-]iso{isovalue, 4 digits}-{mode}.png`. */
export function screenshotName({ isovalue, mode, job = null }) {
  const iso = String(Number(Number(isovalue).toPrecision(4)));
  return `illumgrid-${job ? `${job}-` : ''}iso${iso}-${mode}.png`;
}

/**
 * Download the canvas as a PNG with tEXt chunks `isovalue` (full precision), `mode`, `job` (when
 * known) and `Software`. Call right after drawing: the canvas is read before this returns.
 * @param {HTMLCanvasElement} canvas
 * @param {{isovalue: number, mode: string, job?: string|null}} view
 */
export function saveScreenshot(canvas, view) {
  const fields = { isovalue: String(view.isovalue), mode: view.mode, ...(view.job ? { job: view.job } : {}),
    Software: 'illumgrid viewer' };
  canvas.toBlob(async (blob) => download(await withTextChunks(blob, fields), screenshotName(view)), 'image/png');
}

/** Save `blob` as the file `name` (the browser's download). */
export function download(blob, name) {
  const a = document.createElement('a');
  a.href = URL.createObjectURL(blob);
  a.download = name;
  a.click();
  setTimeout(() => URL.revokeObjectURL(a.href), 1000);
}
