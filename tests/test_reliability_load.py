"""Under load on loopback (many pollers, a few uploaders, the workers baking) no job is lost and no
request gets a 5xx (the load: tests.kit.loadgen). Figures: benchmarks/load.py."""
from __future__ import annotations

import asyncio

import pytest

from tests.kit.loadgen import run_load


@pytest.mark.slow
def test_no_job_lost_and_no_5xx_under_polling_and_uploads(server_factory):
    s = server_factory()
    report = asyncio.run(run_load(s.url, pollers=24, uploaders=3, uploads_each=3,
                                  finish_timeout_s=90))
    figures = report.figures()
    print("load:", figures)
    assert len(report.submitted) == 9, figures
    assert not report.lost, f"jobs lost: {report.lost}"
    assert not report.not_done, f"jobs that did not finish: {report.not_done}"
    assert report.server_errors == 0 and not report.errors, (figures, report.errors[:5])
    assert figures["polls"] > 50, figures
