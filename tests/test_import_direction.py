"""The house's arrows (shared DESIGN.md): each room imports only rooms below it; nobody imports tests/."""

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("vitjax", "convert", "train", "nav", "sim", "results")
# room -> rooms it must never import (directly or lazily inside a function)
FORBIDDEN = {
    "vitjax": {"torch", "convert", "train", "nav", "sim", "results", "tests", "conftest"},
    "nav": {"train", "tests", "conftest"},
    "train": {"nav", "tests", "conftest"},
    "convert": {"train", "nav", "sim", "tests", "conftest"},
    "sim": {"convert", "train", "nav", "tests", "conftest"},
}
# The simulator server runs in its own venv (.simvenv: numpy 1.23, no jax, no vitjax).
SIM_SERVER_SIDE = ("server.py", "labelpass.py", "shims.py", "xvfb.py", "protocol.py")


def _imports(path: Path):
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module.split(".")[0]


def test_rooms_import_only_downwards():
    bad = []
    for room, forbidden in FORBIDDEN.items():
        for path in sorted((ROOT / room).rglob("*.py")):
            bad += [f"{path.relative_to(ROOT)} imports {m}" for m in _imports(path) if m in forbidden]
    for name in SIM_SERVER_SIDE:
        bad += [f"sim/{name} imports {m}" for m in _imports(ROOT / "sim" / name) if m in {"vitjax", "jax", "flax"}]
    assert not bad, bad


def test_no_code_reaches_into_tests():
    for room in PACKAGES:
        for path in sorted((ROOT / room).rglob("*.py")):
            text = path.read_text()
            assert '"tests"' not in text and "'tests'" not in text and "/tests" not in text, path


def test_vitjax_imports_neither_torch_nor_the_simulator():
    code = ("import sys\nimport vitjax, vitjax.nav, vitjax.vit, vitjax.segmenter, vitjax.store, flax\n"
            "loaded = {m.split('.')[0] for m in sys.modules}\n"
            "print(sorted(loaded & {'torch', 'sim', 'convert', 'train', 'nav', 'gym_duckietown'}))\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"
