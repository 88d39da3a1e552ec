"""The page's files (illumgrid/web) served from this process on a loopback port, for the notebook
widget: a notebook page loads the widget's module and the viewer's frame from here, while the
volume and the grid travel over the notebook's own connection (`illumgrid.widget`).

Read-only, files under web/ only, on 127.0.0.1: a browser on the machine of the Python process
reaches it (a remote kernel needs the port forwarded, docs/notebook.md).
"""
from __future__ import annotations

import importlib
import mimetypes
import threading
from functools import lru_cache
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

# The module scripts and the wasm need their own types; the system's table may lack them.
_TYPES = {".js": "text/javascript", ".wasm": "application/wasm", ".html": "text/html", ".css": "text/css"}


def web_dir() -> Path:
    """The folder of the page's files: web/ of the checkout, or illumgrid/web of an installed wheel."""
    return Path(next(iter(importlib.import_module("illumgrid.web").__path__))).resolve()


class _WebHandler(BaseHTTPRequestHandler):
    root: Path

    def log_message(self, *args):  # a notebook's output is no place for an access log
        pass

    def do_GET(self):
        rel = self.path.split("?", 1)[0].split("#", 1)[0]
        file = None
        if rel.startswith("/web/"):
            candidate = self.root.joinpath(*[p for p in rel[len("/web/"):].split("/") if p]).resolve()
            if candidate.is_file() and candidate.is_relative_to(self.root):
                file = candidate
        body = file.read_bytes() if file else b'{"detail": "not found"}'
        ctype = (_TYPES.get(file.suffix) or mimetypes.guess_type(file.name)[0] or "application/octet-stream"
                 if file else "application/json")
        self.send_response(200 if file else 404)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        # The notebook's page is another origin: it imports widget.js from here as a module script.
        self.send_header("Access-Control-Allow-Origin", "*")
        self.send_header("Cache-Control", "no-cache")
        self.end_headers()
        self.wfile.write(body)


@lru_cache(maxsize=1)
def _server() -> ThreadingHTTPServer:
    handler = type("WebHandler", (_WebHandler,), {"root": web_dir()})
    server = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, name="illumgrid-web", daemon=True).start()
    return server


def web_url() -> str:
    """``http://127.0.0.1:PORT/web/`` of this process's server of the page, started on first use."""
    return f"http://127.0.0.1:{_server().server_port}/web/"
