"""A Duckiebot's inverse kinematics: (v, omega) -> wheel duty cycles, as dt-core's kinematics node computes them.

    kin = Kinematics()                                      # DB21J defaults
    kin = Kinematics.from_file("kinematics/vitbot.yaml")    # a robot's own calibration (dt-core's format)
    left, right = kin.wheels(0.22, 1.5)                     # each in [-limit, limit]

The robot's SDK takes raw duty cycles, so the conversion is ours. Per wheel (dt-core, dagu_car/kinematics_node):

    v, omega clipped to [-v_max, v_max], [-omega_max, omega_max]
    u_left  = (v - omega * baseline / 2) / radius * (gain - trim) / k
    u_right = (v + omega * baseline / 2) / radius * (gain + trim) / k
    each clipped to [-limit, limit]

Positive omega turns left (the right wheel runs faster), the Duckietown convention of vitjax/controller.py.
A calibration file is the YAML dt-core saves to /data/config/calibrations/kinematics/<robot>.yaml
(gain, trim, baseline, radius, k, limit, v_max, omega_max, calibration_time); keys it lacks keep the defaults.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

FIELDS = ("gain", "trim", "baseline", "radius", "k", "limit", "v_max", "omega_max")


class CalibrationError(ValueError):
    """A calibration file that cannot be used. One line."""


@dataclasses.dataclass(frozen=True)
class Kinematics:
    gain: float = 1.0        # scales both wheels
    trim: float = 0.0        # > 0 makes the right wheel faster than the left (corrects a drift to the right)
    baseline: float = 0.1    # m between the wheels
    radius: float = 0.0318   # m, wheel radius
    k: float = 27.0          # motor constant: rad/s of wheel per unit duty cycle
    limit: float = 1.0       # largest duty cycle sent
    v_max: float = 1.0       # m/s, input clip
    omega_max: float = 8.0   # rad/s, input clip

    def __post_init__(self):
        for name in FIELDS:
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
                # infinity too: a stop (0, 0) times an infinite gain is NaN, which the clip would turn into full duty
                raise CalibrationError(f"kinematics {name} must be a finite number, got {value!r}")
        for name in ("gain", "baseline", "radius", "k", "limit", "v_max", "omega_max"):
            if getattr(self, name) <= 0:
                raise CalibrationError(f"kinematics {name} must be positive, got {getattr(self, name)}")
        if self.limit > 1.0:  # the motor driver's duty cycle range; DifferentialPWM refuses more
            raise CalibrationError(f"kinematics limit must be at most 1.0, got {self.limit}")
        if abs(self.trim) >= self.gain:  # gain -/+ trim must keep both wheels turning the commanded way
            raise CalibrationError(f"kinematics trim must be within +-gain ({self.gain}), got {self.trim}")

    def wheels(self, v: float, omega: float) -> tuple[float, float]:
        """(left, right) duty cycles for a body command (v m/s, omega rad/s)."""
        v = _clip(v, self.v_max)
        omega = _clip(omega, self.omega_max)
        left = (v - 0.5 * omega * self.baseline) / self.radius * (self.gain - self.trim) / self.k
        right = (v + 0.5 * omega * self.baseline) / self.radius * (self.gain + self.trim) / self.k
        return _clip(left, self.limit), _clip(right, self.limit)

    @classmethod
    def from_file(cls, path: Path | str, **overrides) -> "Kinematics":
        """The calibration in `path` (dt-core's kinematics YAML), then `overrides` (None values ignored)."""
        import yaml  # PyYAML: only needed when a file is given

        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text())
        except OSError as e:
            raise CalibrationError(f"cannot read calibration {path}: {e.strerror or e}") from None
        except yaml.YAMLError as e:
            raise CalibrationError(f"calibration {path} is not YAML: {' '.join(str(e).split())}") from None
        if data is None:  # an empty file: dt-core keeps its defaults too
            data = {}
        if not isinstance(data, dict):
            raise CalibrationError(f"calibration {path} is not a mapping of kinematics parameters")
        values = {name: data[name] for name in FIELDS if name in data}
        try:
            return cls.with_overrides(cls(**values), **overrides)
        except CalibrationError as e:
            raise CalibrationError(f"calibration {path}: {e}") from None

    @staticmethod
    def with_overrides(base: "Kinematics", **overrides) -> "Kinematics":
        unknown = set(overrides) - set(FIELDS)
        if unknown:
            raise TypeError(f"unknown kinematics parameters {sorted(unknown)}")
        return dataclasses.replace(base, **{k: v for k, v in overrides.items() if v is not None})


def _clip(x: float, bound: float) -> float:
    return max(-bound, min(bound, float(x)))
