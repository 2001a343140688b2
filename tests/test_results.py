"""Published numbers: the README's tables are the rendering of results/*.json, and each file says where it came from."""

import dataclasses
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from results import render, table_i
from cli import run_record

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results"
FILES = sorted(RESULTS.rglob("*.json"))


def test_readme_equals_its_rendering_from_results():
    text = (ROOT / "README.md").read_text()
    name = render.first_difference(text)
    assert name is None, f"README block '{name}' differs from results/: run python -m results.render"
    assert render.render(text) == text


def test_check_command_passes_from_the_repo_root():
    proc = subprocess.run([sys.executable, "-m", "results.render", "--check"], cwd=ROOT, capture_output=True,
                          text=True)
    assert proc.returncode == 0, proc.stderr


def _copy_results(tmp_path):
    copy = tmp_path / "results"
    shutil.copytree(RESULTS, copy, ignore=shutil.ignore_patterns("*.py", "__pycache__"))
    return copy


def test_check_fails_on_an_edited_result_and_render_repairs_the_readme(tmp_path):
    copy = _copy_results(tmp_path)
    bench = json.loads((copy / "bench.json").read_text())
    bench["rows"][0]["vitjax"]["peer_rounds"]["images_per_s"] = 99.4  # the peer table shows the peer rounds
    (copy / "bench.json").write_text(json.dumps(bench))
    readme = tmp_path / "README.md"
    shutil.copy(ROOT / "README.md", readme)
    check = [sys.executable, "-m", "results.render", "--check", "--readme", str(readme), "--results", str(copy)]
    proc = subprocess.run(check, cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 1
    assert proc.stderr.count("\n") == 1 and "block 'bench' differs" in proc.stderr, proc.stderr
    assert render.main(["--readme", str(readme), "--results", str(copy)]) == 0  # re-render the copy
    assert "| 99.4 |" in readme.read_text()
    assert subprocess.run(check, cwd=ROOT, capture_output=True).returncode == 0
    assert render.first_difference((ROOT / "README.md").read_text(), copy) == "bench"


def test_every_closed_loop_file_is_a_row_and_a_broken_one_is_named(tmp_path, capsys):
    copy = _copy_results(tmp_path)
    name = sorted((copy / "closed_loop").glob("privileged_*.json"))[0]
    rec = json.loads(name.read_text())
    before = render.closed_loop(copy)
    rec["map"] = "vitjax_elsewhere"
    (copy / "closed_loop" / "privileged_elsewhere.json").write_text(json.dumps(rec))
    after = render.closed_loop(copy)  # the new file is one more row, on its map
    assert len(after.splitlines()) == len(before.splitlines()) + 1 and "| vitjax_elsewhere |" in after
    del rec["runs"]
    (copy / "closed_loop" / "privileged_elsewhere.json").write_text(json.dumps(rec))
    assert render.main(["--check", "--results", str(copy)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "closed_loop/privileged_elsewhere.json lacks 'runs'" in err, err


def test_a_row_names_its_controller_form_speed_and_camera(tmp_path):
    """Rows that differ only in controller form, speed or camera conditions are told apart in the table."""
    copy = _copy_results(tmp_path)
    rec = json.loads(sorted((copy / "closed_loop").glob("vit1_240_bf16_*.json"))[0].read_text())
    ground = {"controller": {"form": "ground"}}
    variants = {"ground": ground, "slow": {**ground, "speed": 0.1}, "fisheye": {**ground, "distortion": True}}
    labels = (", ground controller (round 1) |", ", ground controller (round 1), v 0.10 |",
              ", ground controller (round 1), fisheye camera |")  # no GroundParams recorded: the first round
    before = [render.closed_loop(copy).count(label) for label in labels]
    for name, change in variants.items():
        (copy / "closed_loop" / f"variant_{name}.json").write_text(json.dumps({**rec, **change}))
    table = render.closed_loop(copy)
    assert [table.count(label) - n for label, n in zip(labels, before)] == [1, 1, 1]  # one new row each
    dt = json.loads(sorted((copy / "closed_loop").glob("dtcore_agent_*.json"))[0].read_text())
    (copy / "closed_loop" / "variant_dt.json").write_text(json.dumps({**dt, "speed": 0.22}))
    labels = {**dt, "model": "labels (ground)", "controller": {"form": "ground"}}  # ranked between two kinds
    (copy / "closed_loop" / "variant_labels.json").write_text(json.dumps(labels))
    table = render.closed_loop(copy)
    assert "| dt-core lane follower, agent.yaml, v 0.22 |" in table
    assert table.index("| simulator labels (perfect perception), ground controller (round 1) |") < table.index("| ViT-1")


def test_blocks_must_match_the_renderers():
    with pytest.raises(render.ResultsError, match="lacks the block <!-- results:parity -->"):
        render.render("no blocks here\n")
    text = (ROOT / "README.md").read_text() + "<!-- results:nope -->\n<!-- /results:nope -->\n"
    with pytest.raises(render.ResultsError, match="results:nope --> has no renderer"):
        render.render(text)


@pytest.mark.parametrize("path", FILES, ids=lambda p: str(p.relative_to(RESULTS)))
def test_every_result_says_where_it_came_from(path):
    rec = json.loads(path.read_text())
    for key in ("command", "commit", "machine", "date"):
        assert key in rec, f"{path.name} has no {key!r}"
    assert isinstance(rec["machine"], dict) and rec["machine"].get("cpu_model")
    if path.name == "paper.json":  # the paper's numbers: no command of ours
        assert "CRV 2022" in rec["provenance"]
        return
    assert re.fullmatch(r"[0-9a-f]{40}", rec["commit"]), rec["commit"]
    module = re.fullmatch(r"python -m ([\w.]+)( .*)?", rec["command"]).group(1)
    path = module.replace(".", "/")
    runs_now = (ROOT / (path + ".py")).is_file() or (ROOT / path / "__main__.py").is_file()
    # a module moved since (nav/bench/, train/pretrain/, ...): it was there at the commit the record names
    ran_then = subprocess.run(["git", "cat-file", "-e", f"{rec['commit']}:{path}.py"], cwd=ROOT,
                              capture_output=True).returncode == 0
    assert runs_now or ran_then, module
    if "provenance" in rec:  # transcribed: the commit it came from must exist in this repository's history
        assert rec["provenance"].startswith("transcribed from README at commit " + rec["commit"][:7])
        proc = subprocess.run(["git", "cat-file", "-e", rec["commit"]], cwd=ROOT, capture_output=True)
        if proc.returncode != 128:  # 128: not a git checkout (an unpacked sdist)
            assert proc.returncode == 0, f"{rec['commit']} is not a commit of this repository"


def test_parity_results_are_within_their_bounds():
    rep = json.loads((RESULTS / "parity.json").read_text())
    assert "provenance" not in rep  # measured, not transcribed
    b = rep["bounds"]
    assert all(r["tokens"] <= b["tokens"] and r["attention"] <= b["attention"] for r in rep["vit"])
    assert all(g["vs_torch_float32"] <= b["pos_embed"] for g in rep["pos_embed"])


def test_machine_record_has_the_fields():
    m = run_record.machine()
    assert set(m) >= {"cpu_model", "cpus", "ram_gb", "isa", "gpus", "platform", "python", "jax", "jaxlib"}
    assert m["cpus"] == os.cpu_count() and m["ram_gb"] > 0 and isinstance(m["gpus"], list)
    import jax

    assert m["jax"] == jax.__version__ and m["python"] == ".".join(map(str, sys.version_info[:3]))
    if Path("/proc/cpuinfo").is_file():
        assert m["cpu_model"] and isinstance(m["isa"], list)


def test_record_and_write(tmp_path):
    rec = run_record.record("nav.bench", ["--reps", "2", "--json", "a b.json"])
    assert rec["command"] == "python -m nav.bench --reps 2 --json 'a b.json'"
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True)
    assert rec["commit"] == (head.stdout.strip() if head.returncode == 0 else None)
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ", rec["date"])
    out = run_record.write(tmp_path / "r.json", {"rows": [1], "command": "overridden"}, "x.y", ["--z"])
    assert json.loads((tmp_path / "r.json").read_text()) == out
    assert list(out)[:5] == list(run_record.RECORD_KEYS) and out["command"] == "python -m x.y --z"


def test_run_record_needs_neither_torch_nor_a_jax_backend():
    code = ("import sys; import cli.run_record as r; r.record('m', []); "
            "assert 'torch' not in sys.modules; "
            "from jax._src import xla_bridge; assert not xla_bridge.backends_are_initialized(), 'jax backend started'")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_parity_report_cli_writes_what_the_renderer_reads(tmp_path, monkeypatch):
    pytest.importorskip("torch")
    from convert import parity_report

    monkeypatch.setattr(parity_report, "SIZES", ((32, 48),))
    monkeypatch.setattr(parity_report, "DEPTHS", (1, 2))
    monkeypatch.setattr(parity_report, "POS_GRIDS", ((30, 30), (40, 30)))
    copy = _copy_results(tmp_path)
    assert parity_report.main(["--json", str(copy / "parity.json")]) == 0
    rep = json.loads((copy / "parity.json").read_text())
    assert rep["command"] == f"python -m convert.parity_report --json {copy / 'parity.json'}"
    assert [(r["depth"], r["size"]) for r in rep["vit"]] == [(1, [32, 48]), (2, [32, 48])]
    assert all(0 < r["tokens"] <= 1e-4 and 0 < r["attention"] <= 1e-5 for r in rep["vit"])
    table = render.parity(copy)
    assert "| depth | 32x48 tokens / attn |" in table and "\n| 2  | " in table and "for 30x30..40x30 grids" in table


def test_peer_table_compares_with_the_fastest_f32_peer_and_openvinos_default():
    def fw(s, **extra):
        return {"median_s": s, "images_per_s": 1 / s} | extra

    ratios = {p: {"median": t / 0.02, "range": [t / 0.021, t / 0.019]}
              for p, t in (("torch", 0.05), ("torch-compile", 0.03), ("onnxruntime", 0.025), ("openvino-f32", 0.04),
                           ("openvino", 0.01))}
    row = {"model": "ViT 1 block", "resolution": 240, "vitjax": fw(0.02, ratios=ratios, peer_rounds={"images_per_s": 40.0}),
           "vitjax-bf16": fw(0.0125, ratios={"openvino": {"median": 0.8, "range": [0.7, 0.9]}},
                             share_of_bf16_matmul=0.31),
           "vitjax-ffi": fw(0.016, ratios={"onnxruntime": {"median": 1.5, "range": [1.4, 1.6]}}),
           "vitjax-auto": fw(0.008, ratios={"openvino": {"median": 1.2, "range": [1.1, 1.3]}},
                             auto={"winner": "bfloat16+ffi"}),
           "torch": fw(0.05), "torch-compile": fw(0.03, torch="2.13.0+cpu"), "onnxruntime": fw(0.025, onnxruntime="1.32.0"),
           "openvino-f32": fw(0.04), "openvino": fw(0.01, openvino="2026.4.1-1-x", openvino_precision="bf16")}
    lines = table_i.peer_table([row, {"model": "ViT 3 blocks", "resolution": 240, "vitjax": fw(0.1)}])
    assert len(lines) == 6  # blank, sentence, blank, header, rule, one row (the row without peers is left out)
    assert "ONNX Runtime 1.32.0" in lines[1] and "OpenVINO 2026.4.1 (its default precision here: bf16)" in lines[1]
    assert lines[3].count("|") == lines[4].count("|") == 17
    # vitjax f32's rate from the peer rounds (40.0), the others' own; the fastest f32 peer by paired ratio; what
    # auto picked, its rate and its ratio to OpenVINO's default
    assert lines[5] == ("| ViT 1 block | 240 | 40.0 | 62.5 | 80.0 | 125 (bfloat16+ffi) | 20.0 | 33.3 | 40.0 | 25.0 | 100 | "
                        "1.25 (1.19-1.32) (ONNX Runtime) | 1.50 (1.40-1.60) (ONNX Runtime) | 0.80 (0.70-0.90) | "
                        "1.20 (1.10-1.30) | 31% |")
    ratios["torch"] = {"median": 1.1, "range": [1.0, 1.2]}  # eager PyTorch does best against vitjax in its rounds
    assert "| 1.10 (1.00-1.20) (PyTorch eager) |" in table_i.peer_table([row])[5]
    del row["vitjax-ffi"]  # a file measured without --ffi: the kernel's cells are empty
    assert table_i.peer_table([row])[5].startswith("| ViT 1 block | 240 | 40.0 | - | 80.0 |")
    del row["vitjax-auto"]  # without --auto: no pick, no ratio
    cells = table_i.peer_table([row])[5].split(" | ")
    assert cells[5] == "-" and cells[-2] == "-"


@pytest.mark.parametrize("name, text, says", [
    ("bench.json", "[1, 2]\n", "bench.json is not a JSON object"),
    ("profile_step.json", '{"command": "python -m nav.bench.profile_step", "rows": 5}\n',
     "block 'profile': {results}/profile_step.json does not have the shape it needs (TypeError"),
    ("parity.json", '{"command": "python -m convert.parity_report"}\n',
     "block 'parity': {results}/parity.json does not have the shape it needs (missing field"),
])
def test_render_check_refuses_a_results_file_of_the_wrong_shape_in_one_line(tmp_path, capsys, name, text, says):
    results = tmp_path / "results"
    shutil.copytree(ROOT / "results", results)
    (results / name).write_text(text)
    readme = tmp_path / "README.md"
    readme.write_text((ROOT / "README.md").read_text())
    before = readme.read_bytes()
    for extra in (["--check"], []):
        assert render.main([*extra, "--readme", str(readme), "--results", str(results)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("results.render: error: ") and \
            says.format(results=results) in err[0], err
    assert readme.read_bytes() == before


def test_the_ground_rows_name_the_round_of_their_frozen_parameters():
    """Round 4 turns in place when stopped, round 3 turned the swept arc on, round 2 added the curve slow-down,
    round 1 had neither (GroundParams)."""
    from vitjax.ground_control import GroundParams

    fourth = dataclasses.asdict(GroundParams())
    third = dataclasses.asdict(GroundParams(pass_stopped=False, turn_stopped=0.0))
    second = dataclasses.asdict(GroundParams(swept=False, pass_near=0.0, pass_stopped=False, turn_stopped=0.0))
    first = {k: v for k, v in second.items() if k != "curve_slow"}
    assert [render.ground_round(p) for p in (fourth, third, second, first)] == [4, 3, 2, 1]
