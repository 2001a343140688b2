"""nav.bench.runtimes' refusals (one line, exit 2, before any worker starts); its numbers are a benchmark's
(results/runtimes.json)."""

import pytest

from nav.bench import runtimes


@pytest.mark.parametrize("argv, message", [
    (["--reps", "0"], "--reps must be >= 1, got 0"),
    (["--resolutions", "250"], "--resolutions"),
    (["--depths", "13"], "--depths must be 1..12, got 13"),
])
def test_bad_settings_are_one_line(capsys, argv, message):
    assert runtimes.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("nav.bench.runtimes: error: ") and message in err
