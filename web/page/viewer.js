// Entry point of /view/{id}: wait for the job (or the notebook frame's bytes, or a published
// folder's manifest), load it, fit it to this GPU, then hand it to the controller (controller.js).

import { JobError, describeJob, jobIdFromLocation, loadJobData, loadPublished, manifestUrl, waitForJob } from './loader.js';
import { setTitle, showFailure, showStatus } from './ui.js';
import { embedding } from './embed.js';
import { fitToGpu, textureLimits } from '../mc/detail.js';
import { start } from './controller.js';

const canvas = document.getElementById('view');

async function main() {
  const embed = embedding();  // in the notebook widget's frame: the data comes from the host page
  const published = embed ? null : manifestUrl();  // a published folder's page (cli/publish.py)
  const id = embed || published ? null : jobIdFromLocation();
  if (!id && !embed && !published) { showFailure('No job given.', 'Open /view/{job id} or add ?job={id}.'); return; }
  const gl = document.createElement('canvas').getContext('webgl2');
  if (!gl) {
    showFailure('WebGL2 is not available in this browser.', 'The viewer draws with WebGL2; try a current Chrome, Firefox or Safari.');
    return;
  }
  const limits = textureLimits(gl);
  gl.getExtension('WEBGL_lose_context')?.loseContext();
  // The finest level of the volume that fits this GPU (mc/detail.js), with a note where it is coarser.
  const fitted = async (d) => {
    showStatus('Fitting the volume to this GPU…', { fraction: null });
    const fit = await fitToGpu(d.volume, limits);
    return { ...d, volume: fit.volume, fit: { factor: fit.factor, note: fit.note, dims: d.volume.dims } };
  };

  let data;
  let job = null;
  try {
    if (embed) {
      showStatus('Receiving the volume and illumination grid…', { fraction: null });
      data = await embed.receive();
      start(canvas, await fitted(data), embed);
      return;
    }
    if (published) {
      document.body.dataset.state = 'loading';
      const { manifest, data: loaded } = await loadPublished(published,
        (fraction, detail) => showStatus('Loading volume and illumination grid…', { fraction, detail }));
      setTitle(manifest.title, manifest.caption);
      start(canvas, await fitted(loaded), null, null, manifest.view);
      return;
    }
    // A running job's first partial grid (coarse in value) is enough to start; newer ones follow.
    job = await waitForJob(id, (seen) => {
      if (seen.state === 'queued' || seen.state === 'running') {
        const { fraction, detail } = describeJob(seen);
        document.body.dataset.state = seen.state;
        showStatus(seen.state === 'queued' ? 'The job is queued; waiting for it to start…' : 'The job is still running: baking the illumination grid…',
          { fraction, detail });
      }
    }, 1000, (seen) => seen.grid_version > 0);
    document.body.dataset.state = 'loading';
    showStatus('Loading volume and illumination grid…', { fraction: 0 });
    // ?volume=f32|u16|u8|auto: the download's encoding (worker/formats/encodings.py; default auto).
    data = await loadJobData(id, (fraction, detail) => showStatus('Loading volume and illumination grid…', { fraction, detail }),
      new URLSearchParams(location.search).get('volume') ?? 'auto');
    data = await fitted(data);
  } catch (e) {
    if (e instanceof JobError && e.kind === 'unknown') showFailure('Unknown job.', e.message);
    else if (e instanceof JobError && e.kind === 'failed') showFailure('The job failed.', e.message);
    else if (e instanceof JobError && e.kind === 'cancelled') showFailure('The job was cancelled.', '');
    else showFailure('Could not load the job.', String(e.message ?? e));
    return;
  }
  start(canvas, data, null, job.state === 'done' ? null : { id, job });
}

main().catch((e) => showFailure('The viewer stopped on an error.', String(e?.message ?? e)));
