"""tools/: the scripts that study runs (not part of the package)."""

import subprocess
import sys
from pathlib import Path

from bmil.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_d_action_cue_refuses_a_published_run_whose_discriminator_was_left_out(finished_run, tmp_path):
    assert main(["publish", str(finished_run), "--results", str(tmp_path / "results")]) == 0
    published = next((tmp_path / "results").glob("*/*/seed*"))
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "d_action_cue.py"), str(finished_run), str(published)],
                       capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 2 and r.stdout == ""  # refused before any run was measured, the good one included
    assert "holds the acting networks only (a published run), not the trained discriminator" in r.stderr
    assert "Traceback" not in r.stderr
