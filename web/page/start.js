// Entry point of /: the jobs list, and an upload (drop or pick a file) followed into the viewer.

import { JobError, authorized, describeJob, waitForJob } from './loader.js';

const $ = (id) => document.getElementById(id);
const ACTIVE = new Set(['queued', 'running']);
const REFRESH_ACTIVE_MS = 1000;   // the list while some job bakes
const REFRESH_IDLE_MS = 10000;    // and while none does
const FOLLOW_MS = 500;            // the uploaded job

/** What the page showed, oldest first (read by tests and scripts). */
const shown = { phases: [], messages: [] };
window.illumgridStart = shown;

/** A same-origin path carrying the page's `?token=`, so a link opened from here passes the guard. */
function withToken(path) {
  const token = new URLSearchParams(window.location.search).get('token');
  if (!token) return path;
  const u = new URL(path, window.location.origin);
  u.searchParams.set('token', token);
  return u.pathname + u.search;
}

function showMessage(text) {
  const box = $('message');
  box.hidden = !text;
  box.textContent = text;
  if (text) shown.messages.push(text);
}

/** The upload's or the job's progress: `fraction` null shows a bar without a value, undefined none. */
function showPhase(phase, text, fraction, detail = '') {
  $('phase').hidden = false;
  document.body.dataset.phase = phase;
  $('phase-text').textContent = text;
  $('phase-detail').textContent = detail;
  const bar = $('phase-bar');
  bar.hidden = fraction === undefined;
  if (fraction === undefined || fraction === null) bar.removeAttribute('value'); else bar.value = Math.min(Math.max(fraction, 0), 1);
  shown.phases.push({ phase, text, fraction, detail });
}

/** The sentence for a refused request: the server's own `detail` (ErrorBody), and what to do on 401. */
function refusal(status, body, what) {
  let detail = body;
  try { detail = JSON.parse(body).detail ?? body; } catch { /* not JSON: the text as it is */ }
  if (typeof detail !== 'string') detail = JSON.stringify(detail);
  detail = String(detail).slice(0, 500);
  if (status === 401) {
    return `The server needs an access token (${detail}). Open this page as /?token=… with the token its operator set.`;
  }
  return `${what} was refused (${status}): ${detail}`;
}

const mb = (bytes) => (bytes / 1048576).toFixed(bytes < 1048576 ? 2 : 1);

// ------------------------------------------------------------------------------- the jobs list

function cell(row, ...children) {
  const td = row.insertCell();
  td.append(...children);
  return td;
}

function link(text, href) {
  const a = document.createElement('a');
  a.textContent = text;
  a.href = withToken(href);
  return a;
}

function jobRow(body, job) {
  const row = body.insertRow();
  row.dataset.job = job.id;
  row.dataset.state = job.state;
  const name = document.createElement('code');
  name.textContent = job.id;
  cell(row, name, document.createElement('br'), job.volume.filename || '');
  const state = cell(row, job.state);
  state.className = `state ${job.state}`;
  if (job.error) state.title = job.error;
  const bar = document.createElement('progress');
  bar.max = 1;
  bar.value = job.progress.fraction;
  const { detail } = describeJob(job);
  const ran = job.timings.run_seconds;
  const note = ACTIVE.has(job.state) || ran == null ? detail : `${detail} · baked in ${ran.toFixed(1)} s`;
  const progress = cell(row, bar, document.createElement('br'), note);
  progress.className = 'progress';
  for (const text of job.warnings ?? []) {
    const p = document.createElement('p');
    p.className = 'warning';
    p.textContent = `Warning: ${text}`;
    progress.append(p);
  }
  const [D, H, W] = job.volume.shape_zyx;
  cell(row, `${W}×${H}×${D}`, document.createElement('br'), `${mb(4 * W * H * D)} MB`);
  const links = cell(row, link('viewer', job.links.viewer));
  if (job.state === 'done') links.append(' · ', link('grid', job.links.grid));
  links.append(' · ', link('volume', job.links.volume));
}

let refreshTimer = null;

/** GET /jobs and draw the table; again in a second while a job bakes, else in ten. */
async function refreshJobs() {
  clearTimeout(refreshTimer);
  let next = REFRESH_IDLE_MS;
  try {
    const r = await fetch('/jobs?limit=100', authorized({ cache: 'no-store' }));
    const text = await r.text();
    if (!r.ok) {
      showMessage(refusal(r.status, text, 'Listing the jobs'));
    } else {
      const page = JSON.parse(text);
      const body = $('jobs').tBodies[0];
      body.replaceChildren();
      page.jobs.forEach((job) => jobRow(body, job));
      $('jobs-empty').hidden = page.jobs.length > 0;
      document.body.dataset.jobs = String(page.total);
      if (page.jobs.some((job) => ACTIVE.has(job.state))) next = REFRESH_ACTIVE_MS;
    }
  } catch (e) {
    showMessage(`Could not list the jobs: ${e.message ?? e}`);
  }
  refreshTimer = setTimeout(refreshJobs, next);
}

// ------------------------------------------------------------------------------- the upload

/**
 * The formats the server takes and the raw layout's choices, from the `POST /jobs` form schema
 * (UploadForm in service/models.py): the drop zone's hint is the file field's description.
 */
async function fillRawChoices() {
  const r = await fetch('/openapi.json', authorized());
  if (!r.ok) return;
  const schema = (await r.json()).paths['/jobs'].post.requestBody.content['multipart/form-data'].schema;
  const formats = schema.properties.file?.description?.replace(/^the volume:\s*/, '');
  if (formats) $('formats').textContent = formats;
  for (const [id, field] of [['dtype', 'dtype'], ['byte-order', 'byte_order']]) {
    const prop = schema.properties[field];
    $(id).replaceChildren(...(prop.enum ?? [prop.default]).map((v) => new Option(v, v, v === prop.default, v === prop.default)));
  }
}

let chosen = null;

function choose(file) {
  chosen = file ?? null;
  $('file-name').textContent = chosen ? `${chosen.name} (${mb(chosen.size)} MB)` : '';
  $('submit').disabled = !chosen;
  if (chosen && /\.(raw|bin|dat)$/i.test(chosen.name)) setRaw(true);
}

function setRaw(on) {
  $('raw').checked = on;
  $('raw-options').hidden = !on;
  $('raw-options').disabled = !on;
}

/**
 * The settings JSON with the scene's choices of the form (`scene.preset`, `scene.solid` of
 * BakeSettings) where they differ from the defaults; text that is not a JSON object goes as it is
 * (the server names the problem).
 */
function settingsText() {
  const text = $('settings').value.trim();
  const chosen = Object.fromEntries(['preset', 'solid'].map((id) => [id, $(id)])
    .filter(([, el]) => !el.options[el.selectedIndex].defaultSelected).map(([id, el]) => [id, el.value]));
  if (!Object.keys(chosen).length) return text;
  let settings;
  try { settings = text ? JSON.parse(text) : {}; } catch { return text; }
  if (settings === null || typeof settings !== 'object' || Array.isArray(settings)) return text;
  settings.scene = { ...(settings.scene ?? {}), ...chosen };
  return JSON.stringify(settings);
}

/** The multipart form of `POST /jobs`: settings and the raw layout first, the file last. */
function uploadForm(file) {
  const form = new FormData();
  const settings = settingsText();
  if (settings) form.append('settings', settings);
  if ($('raw').checked) {
    form.append('format', 'raw');
    for (const id of ['shape', 'dtype', 'byte-order', 'spacing']) {
      const el = $(id);
      if (el.value.trim()) form.append(el.name, el.value.trim());
    }
  }
  form.append('file', file, file.name);
  return form;
}

/** POST the file with upload progress; resolves to the JobCreated answer, or null if refused. */
function upload(file) {
  return new Promise((resolve) => {
    const xhr = new XMLHttpRequest();
    xhr.open('POST', '/jobs');
    const auth = authorized().headers?.Authorization;
    if (auth) xhr.setRequestHeader('Authorization', auth);
    const report = (loaded, total) => showPhase('uploading', `Uploading ${file.name}…`,
      total ? loaded / total : null, total ? `${mb(loaded)} / ${mb(total)} MB` : `${mb(loaded)} MB`);
    xhr.upload.onloadstart = () => report(0, file.size);
    xhr.upload.onprogress = (e) => report(e.loaded, e.lengthComputable ? e.total : 0);
    xhr.onload = () => {
      if (xhr.status === 202) { resolve(JSON.parse(xhr.responseText)); return; }
      showPhase('refused', 'The upload was refused.');
      showMessage(refusal(xhr.status, xhr.responseText, 'The upload'));
      resolve(null);
    };
    xhr.onerror = () => {
      showPhase('refused', 'The upload failed.');
      showMessage('The upload failed: the server could not be reached or closed the connection.');
      resolve(null);
    };
    xhr.send(uploadForm(file));
  });
}

/** Follow the uploaded job until it is baked, then open its viewer. */
async function follow(created) {
  const say = (job) => {
    const { fraction, detail } = describeJob(job);
    showPhase(job.state, job.state === 'queued' ? 'Queued; waiting for a worker…' : 'Baking the illumination grid…',
      fraction, detail);
  };
  document.body.dataset.job = created.id;
  showPhase(created.state, 'Queued; waiting for a worker…', 0, `0 / ${created.levels_total} level sets`);
  refreshJobs();
  try {
    const job = await waitForJob(created.id, say, FOLLOW_MS);
    showPhase('done', 'Baked; opening the viewer…', 1);
    window.location.assign(withToken(job.links.viewer));
  } catch (e) {
    const failed = e instanceof JobError && (e.kind === 'failed' || e.kind === 'cancelled');
    showPhase('error', failed ? `The job ${e.kind === 'failed' ? 'failed' : 'was cancelled'}.` : 'Lost track of the job.');
    showMessage(failed ? `Job ${created.id}: ${e.message}` : String(e.message ?? e));
    refreshJobs();
  }
}

function bindUpload() {
  const drop = $('drop');
  // A file dropped anywhere else would make the browser leave the page to show it.
  for (const type of ['dragover', 'drop']) window.addEventListener(type, (e) => e.preventDefault());
  drop.addEventListener('dragover', (e) => { e.preventDefault(); drop.classList.add('over'); });
  drop.addEventListener('dragleave', () => drop.classList.remove('over'));
  drop.addEventListener('drop', (e) => {
    e.preventDefault();
    drop.classList.remove('over');
    choose(e.dataTransfer?.files?.[0]);
  });
  $('file').addEventListener('change', () => choose($('file').files[0]));
  $('raw').addEventListener('change', () => setRaw($('raw').checked));
  $('upload').addEventListener('submit', async (e) => {
    e.preventDefault();
    if (!chosen) return;
    showMessage('');
    $('submit').disabled = true;
    const created = await upload(chosen);
    $('submit').disabled = false;
    if (created) await follow(created);
  });
}

bindUpload();
fillRawChoices().catch((e) => showMessage(`Could not read the server's upload form: ${e.message ?? e}`));
refreshJobs();
document.body.dataset.ready = '1';
