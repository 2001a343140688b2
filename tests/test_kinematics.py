"""dt-core's inverse kinematics against values worked out by hand, and its calibration file."""

import math
import re

import numpy as np
import pytest

from nav.robot.kinematics import CalibrationError, Kinematics

# Defaults: radius * k = 0.0318 * 27 = 0.8586 rad/s of wheel per unit duty, so u = wheel speed (m/s) / 0.8586.
KR = 0.8586


def test_straight():
    left, right = Kinematics().wheels(0.22, 0.0)
    assert left == right == pytest.approx(0.22 / KR)  # 0.256231...
    assert left == pytest.approx(0.2562311, abs=1e-7)


def test_pure_rotation_turns_left_for_positive_omega():
    left, right = Kinematics().wheels(0.0, 2.0)  # each wheel at omega * baseline / 2 = 0.1 m/s
    assert left == pytest.approx(-0.1 / KR) and right == pytest.approx(0.1 / KR)  # -/+ 0.116469
    assert right == pytest.approx(0.1164687, abs=1e-7)


def test_mixed_command():
    left, right = Kinematics().wheels(0.22, 1.0)  # wheels at 0.22 -/+ 0.05 m/s
    assert (left, right) == (pytest.approx(0.17 / KR), pytest.approx(0.27 / KR))


def test_clipping():
    assert Kinematics().wheels(1.0, 0.0) == (1.0, 1.0)  # 1 / 0.8586 = 1.165 is over the limit
    assert Kinematics().wheels(-1.0, 0.0) == (-1.0, -1.0)
    assert Kinematics(limit=0.5).wheels(0.22, 6.0) == (pytest.approx(-0.08 / KR), 0.5)  # right: 0.52 / 0.8586
    # inputs are clipped first: v to v_max (1.0), omega to omega_max (8.0): 20 rad/s rotates as 8 rad/s
    assert Kinematics().wheels(0.0, 20.0) == (pytest.approx(-0.4 / KR), pytest.approx(0.4 / KR))
    assert Kinematics(limit=1.0, v_max=0.1).wheels(0.5, 0.0) == (pytest.approx(0.1 / KR),) * 2


def test_trim_and_gain():
    left, right = Kinematics(trim=0.1).wheels(0.22, 0.0)  # left x (1 - 0.1), right x (1 + 0.1)
    assert left == pytest.approx(0.9 * 0.22 / KR) and right == pytest.approx(1.1 * 0.22 / KR)
    assert (left, right) == (pytest.approx(0.2306080, abs=1e-7), pytest.approx(0.2818542, abs=1e-7))
    assert Kinematics(gain=0.5).wheels(0.22, 0.0) == (pytest.approx(0.11 / KR),) * 2
    assert Kinematics().wheels(0.0, 0.0) == (0.0, 0.0)


def test_calibration_file(tmp_path):
    path = tmp_path / "vitbot.yaml"  # as dt-core's save_calibration writes it
    path.write_text("baseline: 0.1\ncalibration_time: 2024-05-01-10-00-00\ngain: 0.8\nk: 27.0\nlimit: 1.0\n"
                    "omega_max: 8.0\nradius: 0.0318\ntrim: 0.05\nv_max: 1.0\n")
    kin = Kinematics.from_file(path)
    assert (kin.gain, kin.trim, kin.radius) == (0.8, 0.05, 0.0318)
    assert Kinematics.from_file(path, trim=-0.02, gain=None).trim == -0.02  # flags win; None = not given
    left, right = kin.wheels(0.22, 0.0)
    assert (left, right) == (pytest.approx(0.75 * 0.22 / KR), pytest.approx(0.85 * 0.22 / KR))
    (tmp_path / "partial.yaml").write_text("trim: 0.02\n")
    assert Kinematics.from_file(tmp_path / "partial.yaml") == Kinematics(trim=0.02)
    (tmp_path / "empty.yaml").write_text("")
    assert Kinematics.from_file(tmp_path / "empty.yaml") == Kinematics()


@pytest.mark.parametrize("text, fragment", [("gain: [1, 2\n", "is not YAML"), ("- 1\n- 2\n", "is not a mapping"),
                                            ("gain: fast\n", "gain must be a finite number"),
                                            ("gain: .inf\n", "gain must be a finite number, got inf"),
                                            ("trim: -.inf\n", "trim must be a finite number, got -inf"),
                                            ("baseline: .nan\n", "baseline must be a finite number, got nan"),
                                            ("gain: 0\n", "gain must be positive, got 0"),
                                            ("trim: 1.0\n", "trim must be within +-gain (1.0), got 1.0"),
                                            ("radius: 0\n", "radius must be positive"),
                                            ("limit: 1.5\n", "limit must be at most 1.0")])
def test_bad_calibration(tmp_path, text, fragment):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(CalibrationError, match=re.escape(fragment)) as e:
        Kinematics.from_file(path)
    assert "\n" not in str(e.value) and str(path) in str(e.value)


def test_missing_calibration(tmp_path):
    with pytest.raises(CalibrationError, match="cannot read calibration .*nowhere.yaml"):
        Kinematics.from_file(tmp_path / "nowhere.yaml")


def test_a_stop_is_zero_duty_under_every_accepted_calibration():
    """Property over the accepted ranges: whatever calibration is accepted, (0, 0) sends (0, 0), and every
    command gives finite duty cycles within the limit (a NaN would be clipped to full duty)."""
    rng = np.random.default_rng(0)
    extremes = {"gain": (1e-6, 1.0, 1e6), "baseline": (1e-6, 0.1, 1e6), "radius": (1e-6, 0.0318, 1e6),
                "k": (1e-6, 27.0, 1e6), "limit": (1e-6, 0.5, 1.0), "v_max": (1e-6, 1.0, 1e6),
                "omega_max": (1e-6, 8.0, 1e6)}
    tried = 0
    for _ in range(400):
        values = {name: float(rng.choice(choices)) * float(rng.uniform(0.5, 1.0)) for name, choices in extremes.items()}
        values["limit"] = min(values["limit"], 1.0)
        values["trim"] = float(rng.uniform(-0.999, 0.999)) * values["gain"]
        kin = Kinematics(**values)
        assert kin.wheels(0.0, 0.0) == (0.0, 0.0), values
        for v, omega in ((1e9, -1e9), (-0.3, 8.0), (float(rng.normal()), float(rng.normal()))):
            left, right = kin.wheels(v, omega)
            assert all(math.isfinite(w) and abs(w) <= kin.limit for w in (left, right)), (values, v, omega)
        tried += 1
    assert tried == 400
