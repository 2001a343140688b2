"""The run record's `dirty` flag (cli/run_record.py): code changes make a checkout dirty, the results JSONs and
the README a measuring script writes between its rows do not.

Run from the repo root:  .venv/bin/python -m pytest -q tests/test_run_record.py
"""
from __future__ import annotations

import subprocess

from cli import run_record


def git(repo, *args):
    subprocess.run(["git", "-c", "user.email=t@t", "-c", "user.name=t", *args], cwd=repo, check=True,
                   capture_output=True)


def test_outputs_written_between_rows_are_not_dirt_but_code_is(tmp_path, monkeypatch):
    for name in ("results/closed_loop/row_map.json", "results/render.py", "README.md", "vitjax/nav.py"):
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text("0\n")
    git(tmp_path, "init", "-q")
    git(tmp_path, "add", ".")
    git(tmp_path, "commit", "-qm", "start")
    monkeypatch.setattr(run_record, "ROOT", tmp_path)
    assert run_record.dirty() is False
    (tmp_path / "results/closed_loop/row_map.json").write_text("1\n")  # the row before this one
    (tmp_path / "README.md").write_text("re-rendered\n")
    (tmp_path / "runs").mkdir()  # untracked outputs never count
    assert run_record.dirty() is False
    (tmp_path / "results/render.py").write_text("1\n")  # code under results/ does
    assert run_record.dirty() is True
    git(tmp_path, "checkout", "results/render.py")
    (tmp_path / "vitjax/nav.py").write_text("1\n")
    assert run_record.dirty() is True
