"""docs/tutorial.md runs as it is: its bash and python blocks, in order, in an empty folder."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import ROOT

BLOCK = re.compile(r"^```(bash|python)\n(.*?)^```$", re.S | re.M)


@pytest.mark.long
def test_the_tutorial_runs_end_to_end(tmp_path):
    blocks = BLOCK.findall((ROOT / "docs" / "tutorial.md").read_text())
    assert [lang for lang, _ in blocks].count("python") >= 2 and len(blocks) >= 5
    env = dict(os.environ, MPLBACKEND="Agg", PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}")
    for i, (lang, code) in enumerate(blocks):
        cmd = ["bash", "-euo", "pipefail", "-c", code] if lang == "bash" else [sys.executable, "-c", code]
        r = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, f"block {i} ({lang}) failed:\n{code}\n{r.stdout[-1500:]}\n{r.stderr[-3000:]}"
    # what the page says happened did
    assert (tmp_path / "runs" / "compare" / "analysis" / "comparison.csv").is_file()
    assert (tmp_path / "runs" / "mine" / "summary.json").is_file()
