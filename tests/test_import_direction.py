"""The house's arrows: each room imports only rooms below it, no CLI imports another CLI or a private name, no
import cycle, and nobody imports tests/.

Rooms and what they must never import (directly or lazily inside a function):
- vitjax/ (the model library): no other room of this project, never torch;
- cli/ (exit codes, output paths, run records, settings): only the model library below it;
- train/datasets/: no training code (nothing else of train/);
- nav/robot/: neither the harness (nav/closedloop/) nor the benchmarks; nav/closedloop/: not the benchmarks;
- nav/bench/: imported by nobody; nav/ never imports train/, train/ never nav/;
- convert/, sim/: neither train/ nor nav/.
"""

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("vitjax", "cli", "convert", "train", "nav", "sim", "results")
# module prefix -> prefixes it must never import; a module may always import its own room
FORBIDDEN = {
    "vitjax": ("torch", "cli", "convert", "train", "nav", "sim", "results", "tests", "conftest"),
    "cli": ("torch", "convert", "train", "nav", "sim", "results", "tests", "conftest"),
    "nav": ("train", "tests", "conftest"),
    "nav.robot": ("nav.closedloop", "nav.bench"),
    "nav.closedloop": ("nav.bench",),
    "train": ("nav", "tests", "conftest"),
    "train.datasets": ("train",),
    "convert": ("train", "nav", "sim", "tests", "conftest"),
    "sim": ("convert", "train", "nav", "tests", "conftest"),
}
# The simulator server runs in its own venv (.simvenv: numpy 1.23, no jax, no vitjax).
SIM_SERVER_SIDE = ("server.py", "labelpass.py", "shims.py", "xvfb.py", "protocol.py")


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for room in PACKAGES for p in sorted((ROOT / room).rglob("*.py"))}
TREES = {name: ast.parse(path.read_text(), filename=str(path)) for name, path in MODULES.items()}


def _under(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def _imports(tree):
    """(module imported, name taken from it or None) for every absolute import; `from pkg import mod` names the
    module pkg.mod when that is one of ours."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from ((a.name, None) for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            for a in node.names:
                full = f"{node.module}.{a.name}"
                yield (full, None) if full in MODULES else (node.module, a.name)


def _edges(name):
    return {target for target, _ in _imports(TREES[name]) if target in MODULES}


def _is_cli(name) -> bool:
    return any(isinstance(n, ast.FunctionDef) and n.name == "main" for n in TREES[name].body)


def test_rooms_import_only_downwards():
    bad = []
    for name in MODULES:
        rules = [(room, forbidden) for room, forbidden in FORBIDDEN.items() if _under(name, room)]
        for target, _ in _imports(TREES[name]):
            for room, forbidden in rules:
                bad += [f"{name} imports {target}" for f in forbidden if _under(target, f) and not _under(target, room)]
    for file in SIM_SERVER_SIDE:
        tree = ast.parse((ROOT / "sim" / file).read_text())
        bad += [f"sim/{file} imports {t}" for t, _ in _imports(tree) if t.split(".")[0] in {"vitjax", "jax", "flax"}]
    assert not bad, sorted(set(bad))


def test_nothing_imports_the_benchmarks():
    bad = [f"{n} imports {t}" for n in MODULES if not _under(n, "nav.bench")
           for t in _edges(n) if _under(t, "nav.bench")]
    assert not bad, bad


def test_no_cli_imports_another_cli_or_a_private_name():
    clis = {n for n in MODULES if _is_cli(n)}
    bad = [f"{n} imports the CLI {t}" for n in MODULES if not n.endswith("__main__")
           for t in _edges(n) if t in clis and t != n]
    for name, tree in TREES.items():
        modules = {}  # local name -> our module it is bound to
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                for a in node.names:
                    full = a.name if isinstance(node, ast.Import) else f"{node.module}.{a.name}"
                    if full in MODULES:
                        modules[a.asname or a.name] = full
                    elif isinstance(node, ast.ImportFrom) and node.module in MODULES and a.name.startswith("_"):
                        bad.append(f"{name} imports {node.module}.{a.name}")
        bad += [f"{name} uses {modules[n.value.id]}.{n.attr}" for n in ast.walk(tree)
                if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Name) and n.value.id in modules
                and n.attr.startswith("_") and not n.attr.startswith("__") and modules[n.value.id] != name]
    assert not bad, bad


def test_no_import_cycle():
    cycles, state, stack = [], {}, []

    def visit(u):
        state[u] = "open"
        stack.append(u)
        for v in sorted(_edges(u)):
            if state.get(v) == "open":
                cycles.append(" -> ".join(stack[stack.index(v):] + [v]))
            elif v not in state:
                visit(v)
        stack.pop()
        state[u] = "done"

    for name in MODULES:
        if name not in state:
            visit(name)
    # a package's __init__ importing its own submodule is how packages work, not a cycle of concerns
    cycles = [c for c in cycles if not all(_under(m, c.split(" -> ")[0]) for m in c.split(" -> "))]
    assert not cycles, cycles


def test_no_code_reaches_into_tests():
    for room in PACKAGES:
        for path in sorted((ROOT / room).rglob("*.py")):
            text = path.read_text()
            assert '"tests"' not in text and "'tests'" not in text and "/tests" not in text, path


def test_vitjax_imports_neither_torch_nor_the_simulator():
    code = ("import sys\nimport vitjax, vitjax.nav, vitjax.vit, vitjax.segmenter, vitjax.store, flax\n"
            "loaded = {m.split('.')[0] for m in sys.modules}\n"
            "print(sorted(loaded & {'torch', 'sim', 'convert', 'train', 'nav', 'cli', 'gym_duckietown'}))\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"
