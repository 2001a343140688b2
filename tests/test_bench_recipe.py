"""train.bench_recipe's refusals: one line on stderr, exit 2, nothing written (the measurement itself is a
benchmark: it prints numbers, results/pretrain_recipe.json)."""

import pytest

from cli.exit_codes import EXIT_REFUSED
from train import bench_recipe


@pytest.mark.parametrize("argv, message", [
    (["--epochs", "1"], "--epochs must be >= 2, --batch-size >= 1 and --epoch-size >= --batch-size"),
    (["--batch-size", "8", "--epoch-size", "4"], "--epochs must be >= 2"),
])
def test_settings_that_time_nothing_are_refused(tmp_path, capsys, argv, message):
    out = tmp_path / "r.json"
    assert bench_recipe.main(["--preset", "cpu", "--json", str(out), *argv]) == EXIT_REFUSED
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("train.bench_recipe: error: ") and message in err
    assert not out.exists()


def test_a_json_in_a_missing_directory_is_refused_before_training(tmp_path, capsys):
    out = tmp_path / "nowhere" / "r.json"
    assert bench_recipe.main(["--preset", "cpu", "--json", str(out)]) == EXIT_REFUSED
    assert capsys.readouterr().err == f"train.bench_recipe: error: {out.parent} is not a directory\n"
