"""The README's fresh-machine commands and CI stay the same command."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def readme_command(marker):
    text = (ROOT / "README.md").read_text()
    found = re.search(rf"<!-- {marker} -->\s*```bash\n(.+?)\n```", text, re.S)
    assert found, f"README has no {marker} block"
    return found.group(1).strip()


def test_ci_runs_the_readme_test_command():
    ci_lines = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()]
    assert readme_command("test-command") in ci_lines


def test_main_command_uses_bundled_files():
    cmd = readme_command("main-command")
    data = re.findall(r"--data (\S+)", cmd)
    assert data, "the main job trains on a bundled dataset"
    for path in data:
        assert (ROOT / path / "class_names.txt").is_file(), path
