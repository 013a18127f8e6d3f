"""`make help` lists the targets with their help text's variables expanded."""

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(shutil.which("make") is None, reason="make is not installed")
def test_make_help_expands_the_variables_its_text_names():
    text = subprocess.run(["make", "-s", "help", "DAGGER_ROUNDS=3"], cwd=ROOT, capture_output=True, text=True,
                          check=True).stdout
    assert "sweep-dagger" in text and "then 3 DAgger rounds per run" in text
    assert "$(" not in text
