"""The service's size limit: set with `illumgrid serve --max-voxels`, enforced with a 413 naming it."""
from __future__ import annotations

import json
import subprocess
import sys

import httpx
import pytest

from illumgrid.cli.main import build_parser
from illumgrid.cli.client import wait_healthy
from illumgrid.service.config import ServiceConfig
from tests.kit.servers import free_port
from tests.kit.support import TINY_SETTINGS, npy_bytes, sphere_values


def test_default_limit_takes_a_clinical_ct_of_1024_slices(tmp_path):
    assert ServiceConfig(data_dir=tmp_path).max_voxels >= 512 * 512 * 1024
    assert build_parser().parse_args(["serve"]).max_voxels == ServiceConfig(data_dir=tmp_path).max_voxels


def test_serve_max_voxels_refuses_larger_volumes_with_413_and_takes_the_rest(tmp_path):
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    with open(tmp_path / "server.log", "wb") as log:
        proc = subprocess.Popen([sys.executable, "-m", "illumgrid.cli.main", "serve", "--port", str(port),
                                 "--data-dir", str(tmp_path / "data"), "--workers", "0", "--max-voxels", "1000",
                                 "--log-level", "warning"], stdout=log, stderr=subprocess.STDOUT)
    try:
        wait_healthy(url, proc, timeout=60)
        with httpx.Client(base_url=url, timeout=60) as c:
            def post(values):
                return c.post("/jobs", files={"file": ("ball.npy", npy_bytes(values))},
                              data={"settings": json.dumps(TINY_SETTINGS)})

            big = post(sphere_values(12)[:, :, :7])  # 7 x 12 x 12 = 1008 samples
            assert big.status_code == 413, big.text
            assert big.json()["detail"] == "ball.npy: 1008 voxels (7 x 12 x 12) is over the limit of 1000 voxels"
            fits = post(sphere_values(10))  # 1000 samples: at the limit
            assert fits.status_code == 202, fits.text
    finally:
        proc.terminate()
        proc.wait(15)


@pytest.mark.parametrize("bad", ["0", "many"])
def test_serve_max_voxels_must_be_a_positive_whole_number(bad, capsys):
    with pytest.raises(SystemExit) as exit_:
        build_parser().parse_args(["serve", "--max-voxels", bad])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and "argument --max-voxels" in err and "Traceback" not in err, err
