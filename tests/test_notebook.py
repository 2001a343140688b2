"""notebooks/quickstart.ipynb runs headless on the CPU in its tiny setting, on 1 device and on 2 simulated host
devices (the sharded training path), and is committed with its outputs stripped.

The parameters cell is overridden the papermill way: a cell tagged `injected-parameters` right after it sets
TINY = True, RUNS = a temporary folder and DINO_WEIGHTS = None (the random stand-in path, which converts too).
The kernel runs in a temporary working directory, so the notebook writes nothing into the checkout.
"""

import json
import os
import re
import time
from pathlib import Path

import cv2
import nbclient
import nbformat
import numpy as np
import pytest

import vitjax
from nav.robot.overlay import TILE
from train import run_config

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK = ROOT / "notebooks" / "quickstart.ipynb"
DEVICE_FLAG = "--xla_force_host_platform_device_count"
SHOWN = ("contact_sheet", "attention", "curves", "predictions", "nav_step")  # the PNGs the notebook displays


def _parameters_index(nb) -> int:
    tagged = [i for i, c in enumerate(nb.cells) if "parameters" in c.metadata.get("tags", [])]
    assert len(tagged) == 1, f"exactly one cell tagged 'parameters', found {len(tagged)}"
    return tagged[0]


@pytest.fixture(scope="module")
def xla_cache(tmp_path_factory):
    return os.environ["JAX_COMPILATION_CACHE_DIR"]  # the suite's one cache (tests/conftest.py)


def _execute(workdir: Path, devices: int, cache: Path):
    """Run the notebook with `devices` host devices in `workdir`; returns (executed notebook, summary, seconds)."""
    nb = nbformat.read(NOTEBOOK, as_version=4)
    runs = workdir / "runs"
    injected = nbformat.v4.new_code_cell(f"TINY = True\nRUNS = {str(runs)!r}\nDINO_WEIGHTS = None")
    injected.metadata["tags"] = ["injected-parameters"]
    nb.cells.insert(_parameters_index(nb) + 1, injected)
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if not f.startswith(DEVICE_FLAG)]
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=" ".join(flags + [f"{DEVICE_FLAG}={devices}"]),
               JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": str(workdir)}})
    t0 = time.perf_counter()
    try:
        client.execute(env=env)  # raises CellExecutionError, with the cell's traceback, on any error
    finally:
        nbformat.write(nb, workdir / "executed.ipynb")  # kept for a look after a failure
    seconds = time.perf_counter() - t0
    print(f"notebook on {devices} device(s): {seconds:.1f} s")
    return nb, json.loads((runs / "notebook_summary.json").read_text()), seconds


def _png_outputs(nb) -> int:
    return sum("image/png" in o.get("data", {}) for c in nb.cells if c.cell_type == "code" for o in c.outputs)


@pytest.mark.parametrize("devices", [1, 2])
def test_notebook_runs_end_to_end(devices, tmp_path, xla_cache):
    nb, summary, _ = _execute(tmp_path, devices, xla_cache)
    runs = tmp_path / "runs"
    tiny = summary["settings"]  # what the TINY cell chose
    assert summary["tiny"] is True and tiny["resolution"] <= 64 and tiny["blocks"] == 1

    # the devices: seen, used to shard the batch, and recorded by the run itself
    assert summary["device_count"] == devices and len(summary["devices"]) == devices
    assert summary["batch"] == tiny["batch_per_device"] * devices
    assert summary["sharded_over"] == devices
    assert len(summary["trained_on"]) == devices
    config = json.loads((runs / "train" / "config.json").read_text())
    assert config["batch_size"] == summary["batch"] and config["resolution"] == tiny["resolution"]
    for lr in ("lr_head", "lr_finetune"):  # the stated rule: the paper's rates x sqrt(global batch)
        assert config[lr] == pytest.approx(run_config.PAPER[lr] * summary["batch"] ** 0.5)

    # the random stand-in, said loudly, then converted like the real file
    assert summary["random_backbone"] is True
    shown = " ".join(o.get("data", {}).get("text/markdown", "") for c in nb.cells if c.cell_type == "code"
                     for o in c.outputs)
    assert "RANDOM stand-in" in shown
    assert (runs / "backbone" / "meta.json").is_file()

    # every image shown inline; all but the dataset's contact sheet written under RUNS
    assert set(summary["images"]) == set(SHOWN) and _png_outputs(nb) == len(SHOWN)
    images = {}
    for name, path in summary["images"].items():
        path = Path(path)
        assert name == "contact_sheet" or path.is_relative_to(runs), path
        images[name] = cv2.imread(str(path))
        assert images[name] is not None and images[name].ndim == 3, name
    r = tiny["attention_resolution"]
    assert images["attention"].shape[:2] == (2 * r, 4 * r)  # input, mean and 6 heads, 4 tiles a row
    assert images["nav_step"].shape[:2] == (tiny["nav_frames"] * TILE, 3 * TILE)  # frame | classes | masks
    height, width = images["predictions"].shape[:2]  # a row per shown test frame: image | truth | prediction
    assert width % (3 * tiny["resolution"]) == 0 and height == min(6, summary["splits"]["test"]) * width // 3

    # scores at the three (tiny) resolutions over every test patch, and the driving commands
    assert sorted(map(int, summary["scores"])) == tiny["eval_resolutions"]
    for res, s in summary["scores"].items():
        assert s["patches"] == summary["splits"]["test"] * (int(res) // 8) ** 2  # the bundled set ignores none
        assert 0 <= s["miou"] <= 1 and 0 <= s["macc"] <= 1
    assert len(summary["commands"]) == tiny["nav_frames"]
    assert all(abs(c["omega"]) <= 6.0 and c["v"] in (0.0, pytest.approx(0.22)) for c in summary["commands"])

    # the saved run reads back, in the notebook and here
    assert summary["loaded_same_predictions"] is True
    model = vitjax.load(runs / "train")
    assert model.resolution == tiny["resolution"]
    assert json.loads((runs / "train" / "model" / "model.json").read_text())["vit"]["depth"] == tiny["blocks"]
    frame = np.zeros((1, model.resolution, model.resolution, 3), np.uint8)
    assert model.predict(frame).shape == (1, model.resolution // 8, model.resolution // 8)
    assert set(summary["execution_check"]) == {"default precision", "bf16 matmuls", "dense attention"}
    assert summary["execution_check"]["default precision"]["max_abs_log_prob_diff"] == 0.0  # on a CPU: full f32


def test_committed_notebook_is_stripped_and_opens_in_colab():
    nb = nbformat.read(NOTEBOOK, as_version=4)
    nbformat.validate(nb)
    strip = ("strip it: .venv/bin/python -c \"import nbformat as f; p='notebooks/quickstart.ipynb'; nb=f.read(p, 4); "
             "[c.update(outputs=[], execution_count=None) for c in nb.cells if c.cell_type == 'code']; "
             "[c.metadata.pop('execution', None) for c in nb.cells]; f.write(nb, p)\"")
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, f"{cell.source[:60]!r} has outputs: {strip}"
        assert "execution" not in cell.metadata, f"{cell.source[:60]!r} keeps nbclient's timings: {strip}"
    assert "widgets" not in nb.metadata
    first = nb.cells[0]
    assert first.cell_type == "markdown"
    link = re.search(r"https://colab\.research\.google\.com/github/([^/\s]+)/([^/\s]+)/blob/main/(\S+?\.ipynb)",
                     first.source)
    assert link and link.group(3) == NOTEBOOK.relative_to(ROOT).as_posix()
    params = nb.cells[_parameters_index(nb)].source
    assert re.search(r"^TINY = False\b", params, re.M)  # the committed default is the real setting
