"""`python -m nav.show_attention`, the README's main job at this stage: shapes printed, PNG written."""

from pathlib import Path

import cv2
import jax
import pytest

from nav import show_attention
from vitjax import vit

FRAME = Path(__file__).resolve().parents[1] / "nav" / "assets" / "duckietown_frame.jpg"


@pytest.fixture(scope="module")
def backbone(tmp_path_factory):
    config = vit.ViTConfig(depth=1)
    out = tmp_path_factory.mktemp("bb") / "backbone"
    return vit.save(out, vit.init(jax.random.key(0), config), config, {"file": "random"})


def test_writes_attention_sheet(backbone, tmp_path, capsys):
    out = tmp_path / "att.png"
    assert show_attention.main(["--backbone", str(backbone), "--frame", str(FRAME), "--resolution", "64",
                                "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "tokens (1, 65, 384), patch features (1, 8, 8, 384), CLS attention (1, 6, 65)" in text
    sheet = cv2.imread(str(out))
    assert sheet.shape == (2 * 64, 4 * 64, 3)  # input, mean, 6 heads


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["--frame", "missing.jpg"], "cannot read an image from missing.jpg"),
        (["--resolution", "100"], "--resolution must be a positive multiple of 8, got 100"),
        (["--backbone", "nowhere"], "nowhere is not a vitjax backbone directory"),
    ],
)
def test_bad_input_is_one_line(args, fragment, backbone, tmp_path, capsys):
    base = {"--backbone": str(backbone), "--frame": str(FRAME), "--resolution": "64", "--out": str(tmp_path / "a.png")}
    base.update(dict(zip(args[::2], args[1::2])))
    assert show_attention.main([x for kv in base.items() for x in kv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and fragment in err
    assert not (tmp_path / "a.png").exists()
