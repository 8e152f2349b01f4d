"""Scenario files: the IMU a run flies with, and what the filter is told about it.

A scenario is a YAML file shipped in ``sitl/scenarios/`` (``mems``, ``fog``, ``consumer-mems``)
or any path. Keys (1 sigma; absent optional keys are zero)::

    description: str
    imu_rate_hz: float
    gyro:  {bias_sd_degph, noise_degph_per_rthz, [instability_sd_degph, instability_tau_s,
            scale_factor_ppm, misalignment_mrad, quantum_dps]}
    accel: {bias_sd_mps2, noise_mps2_per_rthz, [instability_sd_mps2, instability_tau_s,
            scale_factor_ppm, misalignment_mrad, quantum_mps2]}

The filter's belief (:func:`filter_config`): white noise as in the file; biases as random
constants of sd sqrt(bias^2 + instability^2), driven as random walks with the instability's
Gauss-Markov drive sd sqrt(2/tau) where there is an instability; scale factor, misalignment and
quantisation are not modelled. Initial errors (the hand-over from the autopilot, 1 sigma, drawn
per run and matched by P0): position 5 m per axis, velocity 0.2 m/s per axis (what a GNSS-aided
EKF holds just before GNSS is lost), level tilt b_a / g (the accelerometer bias the autopilot's
levelling absorbs) with a floor of 0.05 deg, heading 1 deg.
"""

import dataclasses
import math
import pathlib

import yaml

from companion.errors import ConfigError
from companion.estimator import FilterConfig
from companion.eskf import ImuNoise
from companion.vision import FixForm
from sitl.imu_model import ImuErrorModel, SensorErrors

SCENARIO_DIR = pathlib.Path(__file__).parent / "scenarios"
DEG_PER_H = math.radians(1.0) / 3600.0
G = 9.80665
INITIAL_POS_SD = 5.0
INITIAL_VEL_SD = 0.2
INITIAL_HEADING_SD = math.radians(1.0)
MIN_LEVEL_SD = math.radians(0.05)

# (yaml key, field, scale to SI, required)
_GYRO_KEYS = (("bias_sd_degph", "bias_sd", DEG_PER_H, True),
              ("noise_degph_per_rthz", "noise_psd", DEG_PER_H, True),
              ("instability_sd_degph", "instability_sd", DEG_PER_H, False),
              ("instability_tau_s", "instability_tau", 1.0, False),
              ("scale_factor_ppm", "scale_factor_sd", 1e-6, False),
              ("misalignment_mrad", "misalignment_sd", 1e-3, False),
              ("quantum_dps", "quantum", math.radians(1.0), False))
_ACCEL_KEYS = (("bias_sd_mps2", "bias_sd", 1.0, True),
               ("noise_mps2_per_rthz", "noise_psd", 1.0, True),
               ("instability_sd_mps2", "instability_sd", 1.0, False),
               ("instability_tau_s", "instability_tau", 1.0, False),
               ("scale_factor_ppm", "scale_factor_sd", 1e-6, False),
               ("misalignment_mrad", "misalignment_sd", 1e-3, False),
               ("quantum_mps2", "quantum", 1.0, False))


@dataclasses.dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    imu_rate_hz: float
    imu: ImuErrorModel


def scenario_names():
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.yaml"))


def load_scenario(name_or_path):
    """A shipped scenario by name, or a YAML file by path. Bad files raise ConfigError."""
    path = pathlib.Path(name_or_path)
    if not path.suffix:
        path = SCENARIO_DIR / f"{name_or_path}.yaml"
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as exc:
        known = ", ".join(scenario_names())
        raise ConfigError(path, None, f"cannot read ({exc.strerror}); shipped scenarios: {known}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(path, None, f"not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(path, None, "expected a mapping")
    _only(data, {"description", "imu_rate_hz", "gyro", "accel"}, path, "")
    rate = _number(data, "imu_rate_hz", path, "", required=True)
    if not rate > 0.0:
        raise ConfigError(path, "imu_rate_hz", f"must be > 0, got {rate}")
    return Scenario(path.stem, str(data.get("description", "")), rate,
                    ImuErrorModel(_sensor(data, "gyro", _GYRO_KEYS, path),
                                  _sensor(data, "accel", _ACCEL_KEYS, path)))


def _only(section, allowed, path, prefix):
    for key in section:
        if key not in allowed:
            raise ConfigError(path, f"{prefix}{key}", f"unknown key; allowed: {', '.join(sorted(allowed))}")


def _number(section, key, path, prefix, *, required):
    if key not in section:
        if required:
            raise ConfigError(path, f"{prefix}{key}", "missing")
        return None
    value = section[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(path, f"{prefix}{key}", f"expected a finite number, got {value!r}")
    return float(value)


def _sensor(data, name, keys, path):
    section = data.get(name)
    if not isinstance(section, dict):
        raise ConfigError(path, name, "missing or not a mapping")
    _only(section, {k for k, *_ in keys}, path, f"{name}.")
    fields = {}
    for key, field, scale, required in keys:
        value = _number(section, key, path, f"{name}.", required=required)
        if value is not None:
            fields[field] = value * scale
    try:
        return SensorErrors(**fields)
    except ValueError as exc:
        raise ConfigError(path, name, str(exc)) from None


def filter_config(scenario, fix_form=FixForm.XY_ATT):
    """The filter's belief for a scenario (see the module docstring): a FilterConfig."""
    g, a = scenario.imu.gyro, scenario.imu.accel

    def walk(errors):
        return errors.instability_sd * math.sqrt(2.0 / errors.instability_tau)

    noise = ImuNoise(g.noise_psd, a.noise_psd, math.hypot(g.bias_sd, g.instability_sd),
                     math.hypot(a.bias_sd, a.instability_sd),
                     gyro_bias_walk_psd=walk(g), accel_bias_walk_psd=walk(a))
    level = max(math.hypot(a.bias_sd, a.instability_sd) / G, MIN_LEVEL_SD)
    return FilterConfig(noise, pos_sd=INITIAL_POS_SD, vel_sd=INITIAL_VEL_SD, level_sd=level,
                        heading_sd=INITIAL_HEADING_SD, fix_form=fix_form)
