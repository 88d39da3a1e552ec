"""The notebook widget's front end in a real headless Chromium: web/page/widget.js loaded by URL, as
anywidget loads it, into a page of another origin (as a notebook's is) with a small anywidget
host, its state and binary buffers those of a real `illumgrid.widget.ViewerWidget`."""
from __future__ import annotations

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import comm
import numpy as np
import pytest
from comm.base_comm import BaseComm

import illumgrid
from illumgrid.worker.demos import make_demo

pytestmark = pytest.mark.browser

TINY = {"transport": {"samples": 4}, "grid": {"resolution": 12, "level_resolution": 8},
        "isovalues": {"method": "uniform", "count": 4}, "wall_resolution": 4, "wall_samples": 8}

# The model API a widget module sees (get, set, on, off, save_changes, send) over the state the
# kernel sent, its buffers put back at their paths as DataViews; `fromKernel` applies an update
# from Python, `synced` holds what save_changes would send to Python.
HOST = """<!doctype html>
<html><head><meta charset="utf-8"><title>widget host</title></head>
<body style="margin: 0"><div id="output"></div>
<script type="module">
class Model {
  constructor(state) { this.state = state; this.listeners = new Map(); this.dirty = {}; this.synced = []; this.sent = []; }
  get(key) { return this.state[key]; }
  set(key, value) { this.state[key] = value; this.dirty[key] = value; this.emit(`change:${key}`); }
  on(event, cb) { if (!this.listeners.has(event)) this.listeners.set(event, new Set()); this.listeners.get(event).add(cb); }
  off(event, cb) { if (!event) this.listeners.clear(); else if (!cb) this.listeners.delete(event); else this.listeners.get(event)?.delete(cb); }
  emit(event) { for (const cb of this.listeners.get(event) ?? []) cb(); }
  save_changes() { this.synced.push(this.dirty); this.dirty = {}; }
  send(content) { this.sent.push(content); }
  fromKernel(patch) { for (const [k, v] of Object.entries(patch)) { this.state[k] = v; this.emit(`change:${k}`); } }
}
const { state, buffer_paths } = await (await fetch('/state.json')).json();
for (const [i, path] of buffer_paths.entries()) {
  const bytes = await (await fetch(`/buffer/${i}`)).arrayBuffer();
  let at = state;
  for (const key of path.slice(0, -1)) at = at[key];
  at[path.at(-1)] = new DataView(bytes);
}
const model = new Model(state);
window.host = { model, rendered: false };
let widget = (await import(state._esm)).default;
if (typeof widget === 'function') widget = await widget();
await widget.initialize?.({ model });
window.host.cleanup = await widget.render({ model, el: document.getElementById('output') });
window.host.rendered = true;
</script></body></html>"""


class LoopbackComm(BaseComm):
    """The kernel's end of a widget's comm, as a notebook server would carry it: what the widget
    publishes is kept in `sent` for the host page; `deliver` hands it a front end's message."""

    def __init__(self, *args, **kwargs):
        self.sent: list[tuple[str, dict, list]] = []
        super().__init__(*args, **kwargs)

    def publish_msg(self, msg_type, data=None, metadata=None, buffers=None, **keys):
        self.sent.append((msg_type, data or {}, list(buffers or [])))

    def deliver(self, state: dict) -> None:
        """A front end's ``update`` of `state` (no buffers), through the widget's own handler."""
        self.handle_msg({"content": {"comm_id": self.comm_id,
                                     "data": {"method": "update", "state": state, "buffer_paths": []}},
                         "buffers": []})

    def last_update(self) -> dict:
        """The state of the last ``update`` the widget sent."""
        return next(d["state"] for t, d, _ in reversed(self.sent) if t == "comm_msg" and d.get("method") == "update")


@pytest.fixture(scope="module")
def widget():
    """The baked head's widget, its comm a `LoopbackComm` (comm's `create_comm` is the hook a
    kernel sets to give widgets its comms)."""
    baked = illumgrid.bake(make_demo("head", size=24), settings=TINY, processes=1, progress=False)
    default = comm.create_comm
    comm.create_comm = LoopbackComm
    try:
        view = baked.show(height=300)
    finally:
        comm.create_comm = default
    assert isinstance(view.comm, LoopbackComm)
    return baked, view


@pytest.fixture(scope="module")
def host(widget):
    """The host page's server (another origin than the widget's own): the page, and the state
    and binary buffers of the widget's ``comm_open`` message as a front end receives them."""
    kind, data, buffers = widget[1].comm.sent[0]
    assert kind == "comm_open", kind
    files = {"/": HOST.encode(), "/state.json": json.dumps({"state": data["state"], "buffer_paths": data["buffer_paths"]}).encode(),
             **{f"/buffer/{i}": bytes(b) for i, b in enumerate(buffers)}}

    class Handler(BaseHTTPRequestHandler):
        def log_message(self, *args):
            pass

        def do_GET(self):
            body = files.get(self.path)
            self.send_response(200 if body is not None else 404)
            self.send_header("Content-Type", "text/html" if self.path == "/" else "application/octet-stream")
            self.end_headers()
            self.wfile.write(body or b"")

    server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{server.server_port}/"
    server.shutdown()
    server.server_close()


def viewer_frame(page):
    """The viewer's frame in the host page, once its first surface is drawn with a whole light set."""
    page.wait_for_function("window.host && window.host.rendered", timeout=30_000)
    for _ in range(300):  # the iframe's URL is its src once its navigation commits, a moment later
        frame = next((f for f in page.frames if "embed=1" in f.url), None)
        if frame is not None:
            break
        page.wait_for_timeout(100)
    assert frame is not None, f"no viewer frame in the host page: {[f.url for f in page.frames]}"
    frame.wait_for_selector("body[data-ready='1']", timeout=60_000)
    frame.evaluate("window.illumgrid.settled()")
    return frame


def picture(frame) -> tuple[np.ndarray, np.ndarray]:
    f = frame.evaluate("window.illumgrid.readFrame()")
    shape = (f["height"], f["width"])
    return np.asarray(f["rgb"], np.float32).reshape(shape + (3,)), np.asarray(f["coverage"], np.float32).reshape(shape)


def wait_drawn(frame, c: float, tol: float) -> None:
    frame.wait_for_function(f"Math.abs(window.illumgrid.state().meshIsovalue - {c}) <= {tol}", timeout=30_000)
    frame.evaluate("window.illumgrid.settled()")


def test_the_widget_draws_the_bake_and_syncs_its_isovalue_both_ways(browser, widget, host):
    baked, w = widget
    page = browser.new_page(viewport={"width": 640, "height": 360})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(host)
    frame = viewer_frame(page)
    assert frame.url.split("/web/")[0] != host.rstrip("/"), "the viewer's frame should come from the widget's own server"

    # The page chose its first isovalue (the trait was None) and told the kernel.
    page.wait_for_function("window.host.model.synced.some((s) => 'isovalue' in s)", timeout=10_000)
    first = page.evaluate("window.host.model.synced.find((s) => 'isovalue' in s)")
    w.comm.deliver(first)
    assert w.isovalue == pytest.approx(first["isovalue"])
    lo, hi = float(baked.isovalues[0]), float(baked.isovalues[-1])
    assert lo < w.isovalue < hi, f"the first isovalue {w.isovalue} is outside the baked range {lo}..{hi}"
    rgb, coverage = picture(frame)
    assert np.isfinite(rgb).all() and coverage.mean() > 0.05, f"the surface covers only {coverage.mean():.1%} of the view"
    assert rgb.max(-1)[coverage > 0.5].mean() > 0, "the drawn view is black"
    triangles = frame.evaluate("window.illumgrid.state().triangles")
    assert triangles > 100

    # Python -> page: setting the trait redraws the surface at the new isovalue.
    w.isovalue = lo + 0.8 * (hi - lo)
    assert w.comm.last_update() == {"isovalue": w.isovalue}, "the trait's change should go out on the comm"
    page.evaluate("(patch) => window.host.model.fromKernel(patch)", w.comm.last_update())
    wait_drawn(frame, w.isovalue, 1e-6)
    rgb2, _ = picture(frame)
    assert frame.evaluate("window.illumgrid.state().triangles") != triangles, "the surface did not change"
    change = np.abs(rgb2 - rgb).mean() / max(rgb.mean(), 1e-9)
    assert change > 0.02, f"the picture changed by only {change:.1%} of its mean"

    # page -> Python: moving the slider sets the trait.
    seen = []
    w.observe(lambda ch: seen.append(ch["new"]), names="isovalue")
    target = lo + 0.3 * (hi - lo)
    frame.locator("#isovalue").fill(str(target))
    page.wait_for_function(f"Math.abs(window.host.model.synced.at(-1).isovalue - {target}) < {(hi - lo) / 500}",
                           timeout=10_000)
    w.comm.deliver(page.evaluate("window.host.model.synced.at(-1)"))
    assert seen and abs(w.isovalue - target) < (hi - lo) / 500, f"the trait is {w.isovalue}, the slider {target}"
    wait_drawn(frame, w.isovalue, 1e-6)
    page.close()
    assert not errors, errors
