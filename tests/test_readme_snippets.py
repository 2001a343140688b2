"""The README's Python snippets run as written, and what they print is what the README shows."""

import re
import subprocess
import sys
from pathlib import Path

import jax

from vitjax import vit

ROOT = Path(__file__).resolve().parents[1]


def readme_block(marker, lang):
    text = (ROOT / "README.md").read_text()
    found = re.search(rf"<!-- {marker} -->\s*```{lang}\n(.+?)\n```", text, re.S)
    assert found, f"README has no {marker} block"
    return found.group(1)


def test_flax_snippet_runs_and_prints_what_the_readme_shows(tmp_path):
    # A converted 3-block stand-in where the snippet expects the user's converted DINO weights.
    config = vit.ViTConfig(depth=3)
    vit.save(tmp_path / "runs" / "dino_vits8_3", vit.init(jax.random.key(0), config), config, {"file": "random"})
    proc = subprocess.run([sys.executable, "-c", readme_block("flax-snippet", "python")], capture_output=True,
                          text=True, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    printed = "\n".join(line.rstrip() for line in proc.stdout.strip("\n").splitlines())
    assert printed == readme_block("flax-tabulate", "text").strip("\n")
    assert "Total Parameters: 5,700,096" in printed  # the count tests/test_vit.py asserts for 3 blocks
