"""The HTML report in a real browser (headless Chromium, ``docs/browser.py``): every figure loads, the verdict
matrix is the first table, the page logs no error; and the check fails on a report with a figure removed.

Without Chromium the test skips, except where ``REDLIGHT_REQUIRE_BROWSER`` is set (``.ci/run`` sets it after
installing Debian's ``chromium``), where it fails."""

import os
import sys
from pathlib import Path

import numpy as np
import pytest
from test_report_stats import paired_run

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "docs"))
from browser import check_page, chromium, screenshot  # noqa: E402

from redlight.report.build import build_report, markdown_to_html  # noqa: E402

if chromium() is None:
    if os.environ.get("REDLIGHT_REQUIRE_BROWSER"):
        raise RuntimeError("REDLIGHT_REQUIRE_BROWSER is set but no chromium is on PATH (apt-get install chromium)")
    pytest.skip("no chromium on PATH (the CI installs Debian's chromium)", allow_module_level=True)


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweep")
    rng = np.random.default_rng(3)
    for seed in (0, 1, 2):
        base = 0.1 + 0.3 * seed + 0.05 * rng.random(10)
        paired_run(root, f"baseline-seed{seed}", {"aux": {"tl": False, "sl": False}}, [], seed, 0.0, base)
        paired_run(root, f"full-seed{seed}", {"aux": {"tl": True, "sl": True}}, ["dccl", "accl"], seed, -0.02, base)
        paired_run(root, f"blind-seed{seed}", {"vision": {"enabled": False}, "aux": {"tl": False, "sl": False}},
                   [], seed, 0.05, base)
    md, page, _ = build_report(root)
    return md, page


def test_every_figure_loads_and_the_verdict_matrix_comes_first(report, tmp_path):
    md, page = report
    seen = check_page(page)
    figures = [line for line in md.read_text().splitlines() if line.startswith("![")]
    assert len(figures) >= 2 and len(seen["images"]) == len(figures)
    assert all(image["width"] > 0 for image in seen["images"]), seen["images"]
    assert seen["first_table_heading"] == "Verdicts against Baseline"
    assert seen["first_table_header"][0] == "condition" and "red overshoot" in seen["first_table_header"]
    assert seen["errors"] == []
    shot = screenshot(page, tmp_path / "first.png")
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and shot.stat().st_size > 10_000


def test_the_check_fails_on_a_report_with_a_figure_removed(report, tmp_path):
    md, page = report
    folder = tmp_path / "broken"
    folder.mkdir()
    for png in page.parent.glob("*.png"):
        if png.name != "paired.png":
            (folder / png.name).write_bytes(png.read_bytes())
    broken = folder / "report.html"
    broken.write_text(markdown_to_html(md.read_text(), folder, title="broken"))
    seen = check_page(broken)
    missing = [image for image in seen["images"] if image["width"] == 0]
    assert [image["alt"] for image in missing] == ["missing figure paired.png"]
    assert seen["errors"]  # the browser reports the image it could not load
