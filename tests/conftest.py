"""Fixtures: a real illumgrid server (uvicorn in a subprocess) on a free loopback port, small
volumes, headless Chromium and pages of the viewer in it (servers: `tests.kit.servers`)."""
from __future__ import annotations

from pathlib import Path

import pytest

from tests.kit.servers import CHROMIUM, CHROMIUM_ARGS, RunningServer, start_server


@pytest.fixture
def server_factory(tmp_path):
    """Start servers with `factory(data_dir=None, **kw)` (`kw` as `start_server` takes them); all
    are stopped at the end. Logs go to tmp_path."""
    started: list[RunningServer] = []

    def factory(data_dir: Path | None = None, **kw) -> RunningServer:
        kw.setdefault("log_dir", tmp_path)
        s = start_server(data_dir or tmp_path / "data", **kw)
        started.append(s)
        return s

    yield factory
    for s in started:
        s.stop()


@pytest.fixture
def server(server_factory) -> RunningServer:
    """One server with 2 workers and a temporary data folder."""
    return server_factory()


@pytest.fixture(scope="module")
def shared_server(tmp_path_factory):
    """One server for a whole test module (tests that only read or add independent jobs)."""
    s = start_server(tmp_path_factory.mktemp("svc") / "data")
    yield s
    s.stop()


# ------------------------------------------------------------------------------- the browser


@pytest.fixture(scope="module")
def browser():
    """Headless Chromium (SwiftShader WebGL2), one per test module."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        yield b
        b.close()


