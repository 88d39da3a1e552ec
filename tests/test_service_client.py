"""The command-line helpers `submit` and `status` against a real server."""
from __future__ import annotations

import json

import numpy as np

from illumgrid.cli.client import status, submit
from tests.kit.support import TINY_SETTINGS, sphere_values
from tests.kit.servers import free_port


def test_submit_and_wait_reports_done_and_status_agrees(server_factory, tmp_path, capsys):
    s = server_factory(token="tok")
    vol, settings = tmp_path / "sphere.npy", tmp_path / "settings.json"
    np.save(vol, sphere_values(16))
    settings.write_text(json.dumps(TINY_SETTINGS))
    assert submit(vol, server=s.url, wait=True, settings_path=settings, token="tok") == 0
    out = capsys.readouterr().out
    job_id = out.split()[1].rstrip(":")
    assert "done, 3/3 level sets" in out and f"/view/{job_id}" in out and "grid.exr" in out
    assert status(job_id, server=s.url, token="tok") == 0
    assert f"{job_id}: done" in capsys.readouterr().out


def test_submit_reports_the_servers_reason_for_refusing(server, tmp_path, capsys):
    bad = tmp_path / "flat.npy"
    np.save(bad, np.ones((8, 8, 8), np.float32))
    assert submit(bad, server=server.url) == 2
    assert "422" in (err := capsys.readouterr().err) and "constant" in err


def test_wrong_token_and_unknown_job_and_no_server_exit_2(server_factory, tmp_path, capsys):
    s = server_factory(token="tok", workers=0)
    assert status("AAAAAAAAAAAAAAAA", server=s.url, token="nope") == 2
    assert "401" in capsys.readouterr().err
    assert status("AAAAAAAAAAAAAAAA", server=s.url, token="tok") == 2
    assert "unknown job" in capsys.readouterr().err
    assert status("AAAAAAAAAAAAAAAA", server=f"http://127.0.0.1:{free_port()}") == 2
    assert submit(tmp_path / "missing.npy", server=s.url) == 2
    assert "no such volume file" in capsys.readouterr().err
