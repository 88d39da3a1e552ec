// Controls and pointer interaction. Knows the DOM, not GL.

const $ = (id) => document.getElementById(id);

/** Show a status message over the canvas; `fraction` null hides the bar. */
export function showStatus(text, { fraction = null, detail = '', error = false } = {}) {
  const box = $('status');
  box.hidden = false;
  box.classList.toggle('error', error);
  $('status-text').textContent = text;
  $('status-detail').textContent = detail;
  const bar = $('progress');
  bar.hidden = fraction === null;
  if (fraction !== null) bar.value = Math.min(Math.max(fraction, 0), 1);
}

export function hideStatus() { $('status').hidden = true; }

/** The viewer stopped: `text` over the canvas as an error, and the page's state 'error'. */
export function showFailure(text, detail = '') {
  showStatus(text, { error: true, detail });
  document.body.dataset.state = 'error';
}

export function setReadout(id, text) { $(id).textContent = text; }

/**
 * A function that takes a time in ms and returns the mean of the last `n` it took, for a readout:
 * browsers whose performance.now() steps by 1 ms (Firefox) time a short frame as 0 or 1, their
 * mean as it is.
 */
export function recentMean(n) {
  const last = [];
  return (ms) => {
    last.push(ms);
    if (last.length > n) last.shift();
    return last.reduce((a, b) => a + b, 0) / last.length;
  };
}

export function setNote(text) { $('note').textContent = text; }

/** The bake's warnings (grid.exr's `bake.warnings`, each naming the setting to change), if any. */
export function setBakeWarnings(warnings) {
  const box = $('bake-warnings');
  box.hidden = !warnings?.length;
  box.textContent = (warnings ?? []).map((w) => `Warning: ${w}`).join('\n');
}

/** The bake's estimate of the view's error (loader.js `errorEstimate`) and its isovalues. */
let estimate = null;

/**
 * The estimated error (a fraction) at isovalue `c`: linear between the two baked levels around
 * it, the end one's outside; null without an estimate or where neither level has one.
 */
export function errorAt(c) {
  if (!estimate) return null;
  const { isovalues, perLevel } = estimate;
  const L = isovalues.length;
  let l = 0;
  while (l < L - 2 && c > isovalues[l + 1]) l++;
  const t = L > 1 ? Math.min(Math.max((c - isovalues[l]) / (isovalues[l + 1] - isovalues[l] || 1), 0), 1) : 0;
  const [a, b] = [perLevel[l], perLevel[Math.min(l + 1, L - 1)]];
  if (a < 0 && b < 0) return null;
  return a < 0 ? b : b < 0 ? a : a + t * (b - a);
}

/** Green below 2 %, through yellow, red from 15 %: a log scale of the estimated error. */
export function errorColour(e) {
  const x = Math.min(Math.max(Math.log(e / 0.02) / Math.log(0.15 / 0.02), 0), 1);
  return `hsl(${Math.round(120 * (1 - x))}, 75%, 45%)`;
}

function showError(c) {
  const e = errorAt(c);
  $('isovalue-error').textContent = e === null ? '' : `± ${(100 * e).toFixed(e < 0.1 ? 1 : 0)} % (estimated)`;
}

/**
 * Show the bake's error estimate: the current isovalue's figure next to the slider and a strip
 * along the slider coloured by it. `errorEstimate` null (a file without one) hides both.
 * @param {Float32Array} isovalues  the baked isovalues, ascending
 * @param {{perLevel: Float32Array, overall: number} | null} errorEstimate
 * @param {{lo: number, hi: number}} range  the slider's
 */
export function setErrorEstimate(isovalues, errorEstimate, range) {
  estimate = errorEstimate ? { isovalues, perLevel: errorEstimate.perLevel } : null;
  const strip = $('error-strip');
  strip.hidden = !estimate;
  if (estimate) {
    const ctx = strip.getContext('2d');
    const w = strip.width;
    for (let x = 0; x < w; x++) {
      const e = errorAt(range.lo + ((x + 0.5) / w) * (range.hi - range.lo));
      ctx.fillStyle = e === null ? '#333' : errorColour(e);
      ctx.fillRect(x, 0, 1, strip.height);
    }
    const o = errorEstimate.overall;
    strip.title = `Estimated error of the view along the isovalue range${o >= 0 ? ` (overall ${(100 * o).toFixed(1)} %)` : ''}: green below 2 %, red from 15 %`;
  }
  showError(Number($('isovalue').value));
}

/** The bake's progress while the view shows a partial grid; null hides it. */
export function setBakeProgress(text) {
  const box = $('bake-progress');
  box.hidden = text === null;
  box.textContent = text ?? '';
}

/**
 * Wire the panel's controls to handlers.
 * @param {{lo: number, hi: number, value: number}} range  the baked isovalue range
 * @param {object} on  {isovalue(c), mode(m), specular(b), walls(b), exposure(ev), resetView(), screenshot()}
 * @returns {{setIsovalue(c): void, setMode(m): void, setOptions(o): void}}  update the controls from code
 */
export function bindControls(range, on) {
  $('panel').hidden = false;
  const slider = $('isovalue');
  slider.min = String(range.lo);
  slider.max = String(range.hi);
  slider.step = String((range.hi - range.lo) / 1000 || 'any');
  const showIso = (c) => { $('isovalue-value').textContent = Number(c).toPrecision(4); showError(Number(c)); };
  const setIsovalue = (c) => { slider.value = String(c); showIso(c); };
  setIsovalue(range.value);
  slider.addEventListener('input', () => { showIso(slider.value); on.isovalue(Number(slider.value)); });

  let playing = null;
  const play = $('play');
  const stop = () => {
    if (playing) cancelAnimationFrame(playing.raf);
    playing = null;
    play.setAttribute('aria-pressed', 'false');
    play.textContent = '▶';
  };
  play.addEventListener('click', () => {
    if (playing) { stop(); return; }
    play.setAttribute('aria-pressed', 'true');
    play.textContent = '⏸';
    let dir = 1;
    let last = performance.now();
    const period = 8000; // ms for one sweep across the range
    const step = (now) => {
      const span = range.hi - range.lo;
      let c = Number(slider.value) + (dir * span * (now - last)) / period;
      last = now;
      if (c >= range.hi) { c = range.hi; dir = -1; }
      if (c <= range.lo) { c = range.lo; dir = 1; }
      setIsovalue(c);
      on.isovalue(c);
      playing.raf = requestAnimationFrame(step);
    };
    playing = { raf: requestAnimationFrame(step) };
  });

  const radios = document.querySelectorAll('input[name=mode]');
  radios.forEach((r) => r.addEventListener('change', () => { if (r.checked) on.mode(r.value); }));
  const setMode = (m) => radios.forEach((r) => { r.checked = r.value === m; });
  $('specular').addEventListener('change', (e) => on.specular(e.target.checked));
  $('walls').addEventListener('change', (e) => on.walls(e.target.checked));
  const exposure = $('exposure');
  exposure.addEventListener('input', () => {
    $('exposure-value').textContent = `${Number(exposure.value) > 0 ? '+' : ''}${exposure.value} EV`;
    on.exposure(Number(exposure.value));
  });
  $('reset-view').addEventListener('click', () => on.resetView());
  $('screenshot').addEventListener('click', () => on.screenshot());
  const setOptions = ({ specular, walls, exposureEv } = {}) => {
    if (specular !== undefined) $('specular').checked = specular;
    if (walls !== undefined) $('walls').checked = walls;
    if (exposureEv !== undefined) {
      exposure.value = String(exposureEv);
      $('exposure-value').textContent = `${exposureEv > 0 ? '+' : ''}${exposureEv} EV`;
    }
  };
  return { setIsovalue, setMode, setOptions };
}

/**
 * Mouse and touch: left drag orbits, right or shift drag pans, wheel or pinch zooms.
 * @param {() => void} changed  called after every camera change
 */
export function bindOrbit(canvas, camera, changed) {
  const pointers = new Map();
  let pinch = 0;
  canvas.addEventListener('contextmenu', (e) => e.preventDefault());
  canvas.addEventListener('pointerdown', (e) => {
    canvas.setPointerCapture(e.pointerId);
    pointers.set(e.pointerId, { x: e.clientX, y: e.clientY, pan: e.button === 2 || e.shiftKey });
  });
  const end = (e) => { pointers.delete(e.pointerId); pinch = 0; };
  canvas.addEventListener('pointerup', end);
  canvas.addEventListener('pointercancel', end);
  canvas.addEventListener('pointermove', (e) => {
    const p = pointers.get(e.pointerId);
    if (!p) return;
    const h = canvas.clientHeight || 1;
    const dx = (e.clientX - p.x) / h;
    const dy = (e.clientY - p.y) / h;
    p.x = e.clientX;
    p.y = e.clientY;
    if (pointers.size === 2) {
      const [a, b] = [...pointers.values()];
      const d = Math.hypot(a.x - b.x, a.y - b.y);
      if (pinch) camera.zoom(pinch / d);
      pinch = d;
    } else if (p.pan) {
      camera.pan(dx, dy);
    } else {
      camera.orbit(-dx * 3, dy * 3);
    }
    changed();
  });
  canvas.addEventListener('wheel', (e) => {
    e.preventDefault();
    camera.zoom(Math.exp(e.deltaY * 0.001));
    changed();
  }, { passive: false });
}

/** A published page's title (the document's and the panel's heading) and caption, where given. */
export function setTitle(title, caption) {
  if (title) { document.title = title; $('title').textContent = title; }
  $('caption').textContent = caption ?? '';
  $('caption').hidden = !caption;
}
