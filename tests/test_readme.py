"""The README's Python examples run as written (in a fresh interpreter, in a temporary folder)."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
BLOCKS = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)


def test_readme_has_examples():
    assert len(BLOCKS) >= 3


# The examples at the suite's sizes: each substitution must find its text, so an edited
# example is not run at full size unnoticed (the code runs as written otherwise).
SMALLER = (("horizon=2.0", "horizon=0.2"), ("horizon=1.0", "horizon=0.1"),
           ("simulations=4000", "simulations=200"), ("ensemble=8", "ensemble=2"),
           ("press_scenario(1.5,", "press_scenario(0.3,"))


@pytest.mark.slow
def test_readme_examples_run(tmp_path):
    # The blocks build on one another (the tuning example reuses the quick start's names).
    script = "\n\n".join(BLOCKS)
    for full, small in SMALLER:
        assert full in script, f"README examples no longer contain {full!r}: update SMALLER"
        script = script.replace(full, small)
    path = tmp_path / "readme_examples.py"
    path.write_text(script)
    proc = subprocess.run([sys.executable, str(path)], cwd=tmp_path, capture_output=True,
                          text=True, timeout=600, env={**os.environ, "MPLBACKEND": "Agg"})
    assert proc.returncode == 0, proc.stderr[-3000:]
