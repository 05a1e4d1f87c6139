"""The `vxp` command itself: what every subcommand shares."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPOSITORY = Path(__file__).resolve().parents[2]


def test_a_reader_that_goes_away_ends_the_command_quietly(town: Path) -> None:
    """`vxp show DS | head -1` and the like: the closed pipe ends the command without a traceback."""
    child = subprocess.Popen([sys.executable, "-m", "vxp.cli", "show", str(town)], cwd=REPOSITORY,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    child.stdout.close()  # before the child has written anything: its writes meet a closed pipe
    stderr = child.stderr.read().decode()
    assert child.wait(timeout=120) == 141
    assert stderr == ""
