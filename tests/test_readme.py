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


def _layout_section() -> str:
    text = (ROOT / "README.md").read_text()
    found = re.search(r"^## Layout\n(.+?)(?=^## |\Z)", text, re.S | re.M)
    assert found, "README has no Layout section"
    return found.group(1)


def test_layout_names_every_room_and_only_what_exists():
    """The Layout section and the tree agree: every package folder is named there (as `room/sub/`), and every
    file or folder it names in backticks exists (a bare `name.py` inside the room its line opens)."""
    section = _layout_section()
    rooms = sorted(str(p.parent.relative_to(ROOT)) + "/" for p in ROOT.glob("*/**/__init__.py")
                   if not any(part.startswith(".") for part in p.relative_to(ROOT).parts))
    missing = [r for r in rooms if f"`{r}`" not in section]
    assert not missing, f"the README's Layout section does not name {missing}"
    stale = []
    for item in re.split(r"^- ", section, flags=re.M)[1:]:
        room = re.match(r"`([\w/]+/)`", item)
        base = ROOT / room.group(1) if room else ROOT
        for name in re.findall(r"`([\w./]+(?:\.py|\.sh|/))`", item):
            here = [base / name, ROOT / name] + [p for p in base.rglob(name.rstrip("/")) if "/" not in name.rstrip("/")]
            if not any(p.exists() for p in here):
                stale.append(name)
    assert not stale, f"the README's Layout section names what does not exist: {stale}"
