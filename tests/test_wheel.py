"""The package as a user installs it: the wheel built from the repository, installed into a fresh
virtual environment, serves the whole page from there (shaders and WebAssembly included)."""
from __future__ import annotations

import shutil
import site
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import httpx
import pytest

from tests.kit.servers import REPO_ROOT, free_port
from tests.kit.support import TINY_SETTINGS, done, open_page, sphere_values, submit, wait_until

pytestmark = [pytest.mark.slow, pytest.mark.browser]


def run(*args, **kw) -> subprocess.CompletedProcess:
    r = subprocess.run([str(a) for a in args], capture_output=True, text=True, timeout=600, **kw)
    assert r.returncode == 0, f"{' '.join(map(str, args))} failed:\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}"
    return r


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """A fresh venv holding the built wheel (its dependencies borrowed from this environment's
    site-packages by a plain path entry, so no editable hook of the checkout is loaded)."""
    tmp = tmp_path_factory.mktemp("wheel")
    source = tmp / "source"  # a copy of what the package is made of: no build/ left from before
    for folder in ("api", "cli", "worker", "service", "web"):
        shutil.copytree(REPO_ROOT / folder, source / folder, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(REPO_ROOT / "pyproject.toml", source)
    run(sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", tmp / "dist", source)
    wheel = next((tmp / "dist").glob("illumgrid-*.whl"))
    venv = tmp / "venv"
    run(sys.executable, "-m", "venv", "--without-pip", venv)
    py = venv / "bin" / "python"
    target = Path(run(py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])").stdout.strip())
    (target / "borrowed.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    run(py, "-m", "pip", "install", "-q", "--no-deps", "--no-index", wheel)
    return wheel, venv, target


def test_the_wheel_holds_one_package_with_the_whole_page(installed):
    wheel, _, _ = installed
    names = set(zipfile.ZipFile(wheel).namelist())
    page = [p.relative_to(REPO_ROOT).as_posix() for p in (REPO_ROOT / "web").rglob("*")
            if p.is_file() and p.suffix in (".html", ".js", ".css", ".wasm", ".c", ".sh", ".ico")]
    missing = [p for p in page if f"illumgrid/{p}" not in names]
    assert not missing, f"page files left out of the wheel: {missing}"
    assert "illumgrid/web/mc/wasm/mc.wasm" in names and "illumgrid/web/light/rest.glsl.js" in names
    assert "illumgrid/worker/bake.py" in names and "illumgrid/service/app.py" in names
    assert "illumgrid/__init__.py" in names and "illumgrid/widget.py" in names, "the Python API is left out"
    tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert tops == {"illumgrid"}, f"the wheel installs other top-level names: {tops}"


def test_serve_from_the_fresh_venv_shows_the_viewer_with_its_webassembly(installed, tmp_path, browser):
    _, venv, target = installed
    where = run(venv / "bin" / "python", "-c", "import illumgrid.service.app as a; print(a.__file__)",
                cwd=tmp_path).stdout.strip()
    assert Path(where).is_relative_to(target), f"illumgrid imported from {where}, not the fresh venv"
    port = free_port()
    server = subprocess.Popen([venv / "bin" / "illumgrid", "serve", "--port", str(port), "--data-dir",
                               tmp_path / "data", "--workers", "1", "--log-level", "warning"], cwd=tmp_path,
                              start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        with httpx.Client(base_url=url, timeout=30) as client:
            deadline = time.monotonic() + 60
            while True:
                try:
                    if client.get("/healthz").status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                assert server.poll() is None and time.monotonic() < deadline, "the installed server did not start"
                time.sleep(0.2)
            wasm = client.get("/web/mc/wasm/mc.wasm")
            assert wasm.status_code == 200 and wasm.content == (REPO_ROOT / "web" / "mc" / "wasm" / "mc.wasm").read_bytes()
            job_id = submit(client, sphere_values(16), TINY_SETTINGS)["id"]
            wait_until(client, job_id, done)
        page, errors = open_page(browser, f"{url}/view/{job_id}")
        failed: list[str] = []
        page.on("response", lambda r: failed.append(f"{r.status} {r.url}") if r.status >= 400 else None)
        page.wait_for_selector("body[data-ready='1']", timeout=90_000)
        engines = page.evaluate("window.__meshEngines")
        page.close()
    finally:
        server.terminate()
        server.wait(30)
    assert not failed and not errors, (failed, errors)
    assert engines and set(engines) == {"wasm"}, f"meshes made by {engines}, not the WebAssembly engine"
