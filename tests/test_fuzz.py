"""Fuzz TabularQ's boundary in a subprocess, so that a crash of the interpreter fails the test (see fuzz_boundary.py)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest


@pytest.mark.slow
def test_random_spaces_observations_and_rewards_never_crash_and_are_refused_exactly() -> None:
    script = Path(__file__).with_name("fuzz_boundary.py")
    done = subprocess.run([sys.executable, str(script), "300", "9"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, f"exit {done.returncode} (negative: killed by a signal)\n{done.stderr[-3000:]}"
    counts = re.search(r"300 cases: (\d+) learned, (\d+) refused", done.stdout)
    assert counts, done.stdout
    assert int(counts.group(1)) >= 50 and int(counts.group(2)) >= 50  # both branches are exercised
