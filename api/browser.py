"""The headless browser the page is drawn in outside a user's own: Debian's Chromium, drawing WebGL2
with SwiftShader (a CPU rasteriser), so it runs on any machine. Used by the command line's
snapshots and movies (illumgrid.cli) and by the tests and benchmarks."""
from __future__ import annotations

from pathlib import Path

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
