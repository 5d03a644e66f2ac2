"""Typed settings (vehicle, map, MPPI, sim, ADO) that load from a TOML file and are validated on load.

Every field carries its unit and its allowed range in the dataclass metadata; a value out of
range, of the wrong type, or an unknown key raises :class:`ConfigError` naming the section, the
field and the value. The defaults are the dataclass defaults below.

Example::

    cfg = load_config("my_run.toml")          # missing sections/fields keep their defaults
    cfg = replace_in(cfg, "mppi", samples=256)
"""

from __future__ import annotations

import dataclasses
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


class ConfigError(ValueError):
    """A setting is unknown, of the wrong type, or out of range."""


def _f(default: Any, lo: float | None = None, hi: float | None = None, unit: str = "", doc: str = ""):
    """A dataclass field with its allowed closed range [lo, hi] and unit in metadata."""
    return field(default=default, metadata={"lo": lo, "hi": hi, "unit": unit, "doc": doc})


@dataclass(frozen=True)
class VehicleConfig:
    """A 1/10-scale four-wheel-drive crawler (Axial SCX10 II class, the paper's platform type).

    Sources of the numbers:

    * Geometry: Axial SCX10 II spec sheet: wheelbase 313 mm; overall width about 241 mm at the
      tyres, so the track (tyre centre to centre) is 241 - 45 (1.9" tyre width) = 196 mm; 1.9"
      tyres of about 108 mm diameter (radius 0.055 m); RTR mass about 2.3 kg, plus about 1 kg of
      compute, camera and battery as on the paper's robot.
    * Steering servo: 0.16 s / 60 deg, about 6.5 rad/s.
    * Drive: a 35-turn brushed 540 crawler motor on a 2S LiPo (7.4 V nominal). No maker publishes
      a KV for it; 2000 rpm/V (14,800 rpm free at 7.4 V) sits in the 13,000-16,000 rpm range
      quoted for 35T 540 cans (free speed scales as 1 / turns from the 27T stock motor of Axial's
      SCX10 RTRs). Overall reduction about 35:1 (87/20 spur/pinion of the SCX10 RTR, about
      2.6:1 in the transmission and 40/13 in the axles; approximate, from the SCX10 gear chart).
      Free wheel speed 2000 * 7.4 / 35 rpm = 44.3 rad/s, 2.44 m/s on the 0.055 m tyre, above
      ``max_speed``. Stall torque per wheel: Kt = 60 / (2 pi KV) = 4.8 mN m/A, stall current
      about 7.4 V / 0.2 ohm (armature, brushes, ESC) = 37 A, 0.18 N m at the motor, times 35 and
      a 75% drivetrain efficiency over four wheels = 1.2 N m.
    """

    wheelbase: float = _f(0.313, 0.05, 2.0, "m", "front-to-rear axle distance")
    track: float = _f(0.196, 0.05, 2.0, "m", "left-to-right wheel distance")
    length: float = _f(0.50, 0.05, 3.0, "m", "chassis length")
    width: float = _f(0.28, 0.05, 2.0, "m", "chassis width")
    mass: float = _f(3.2, 0.1, 100.0, "kg", "total mass")
    wheel_radius: float = _f(0.055, 0.01, 0.5, "m", "tyre radius")
    ride_height: float = _f(0.11, 0.0, 1.0, "m", "body origin above the wheel-contact plane")
    clearance: float = _f(0.07, 0.0, 1.0, "m", "lowest chassis point above the wheel-contact plane")
    max_steer: float = _f(0.50, 0.05, 1.2, "rad", "steering limit (front wheels)")
    steer_rate: float = _f(6.5, 0.1, 100.0, "rad/s", "steering servo rate limit")
    max_speed: float = _f(2.0, 0.1, 20.0, "m/s", "forward speed limit (the ESC's largest speed target)")
    min_speed: float = _f(-1.0, -20.0, 0.0, "m/s", "reverse speed limit (negative)")
    wheel_torque: float = _f(1.2, 0.01, 100.0, "N m", "stall torque per wheel at full battery voltage")
    motor_kv: float = _f(2000.0, 10.0, 1e5, "rpm/V", "motor speed constant (35T brushed 540)")
    battery_voltage: float = _f(7.4, 1.0, 100.0, "V", "battery voltage (2S LiPo nominal)")
    gear_ratio: float = _f(35.0, 1.0, 1000.0, "", "motor turns per wheel turn")
    suspension_travel: float = _f(0.03, 0.0, 0.3, "m", "suspension travel each way")


@dataclass(frozen=True)
class MapConfig:
    """The robot-centric 2.5D elevation map."""

    size: float = _f(12.8, 0.5, 100.0, "m", "side of the square window centred on the robot; "
                     "half of it must cover the rollouts' reach at the target speed (checked)")
    resolution: float = _f(0.05, 0.005, 1.0, "m", "cell side")
    measurement_std: float = _f(0.01, 1e-5, 1.0, "m", "height noise of one depth return")
    max_variance: float = _f(0.04, 1e-6, 100.0, "m^2", "cells above this variance count as unknown for the planner")
    process_noise: float = _f(1e-4, 0.0, 1.0, "m^2/s", "growth rate of a cell's variance (random-walk terrain): "
                              "1e-4 is 1 cm per sqrt(s); a cell unseen for (max_variance / process_noise) s is forgotten")
    recentre_cells: int = _f(4, 1, 1000, "cells", "recentre once the robot is this far off centre")


@dataclass(frozen=True)
class MPPIConfig:
    """MPPI (paper Sec. III-A, V-A2) and its critics."""

    samples: int = _f(2000, 2, 1_000_000, "", "K, sampled control sequences (>= 2: the nominal and the stop sample)")
    horizon: int = _f(30, 1, 1000, "steps", "H, model steps per rollout")
    dt: float = _f(0.15, 1e-3, 2.0, "s", "model step")
    rate_hz: float = _f(50.0, 0.1, 1000.0, "Hz", "control rate")
    temperature: float = _f(10.0, 1e-6, 1e6, "", "lambda, initial softmax temperature (adapted each cycle, see ess_min)")
    temperature_min: float = _f(1e-3, 1e-6, 1e6, "", "lower bound of the adapted temperature")
    temperature_max: float = _f(500.0, 1e-6, 1e6, "", "upper bound of the adapted temperature; at most crash_cost / 10, "
                                "so a crashing sample keeps a weight below e^-10 of the best one (checked)")
    ess_min: float = _f(0.025, 1e-4, 1.0, "", "effective sample size band, as a fraction of K: the temperature is "
                        "re-solved when the ESS leaves [ess_min, ess_max] K (equal temperature bounds fix it)")
    ess_max: float = _f(0.10, 1e-4, 1.0, "", "upper end of the ESS band, a fraction of K")
    sigma_speed: float = _f(0.4, 0.0, 10.0, "m/s", "noise std of the speed command")
    sigma_steer: float = _f(0.25, 0.0, 2.0, "rad", "noise std of the steering command")
    noise_smoothing: float = _f(0.6, 0.0, 0.99, "", "AR(1) coefficient of the noise over the horizon")
    seed: int = _f(0, 0, 2**31 - 1, "", "base seed; cycle c uses seed + c")
    target_speed: float = _f(1.2, 0.0, 20.0, "m/s", "preferred cruise speed")
    slow_radius: float = _f(1.2, 0.05, 100.0, "m", "the target speed tapers to 0 over this distance before the goal")
    # critics (weight 0 disables one)
    w_path: float = _f(4.0, 0.0, 1e6, "1/m^2", "squared distance to the global path")
    w_speed: float = _f(0.5, 0.0, 1e6, "s^2/m^2", "squared deviation from target speed")
    w_progress: float = _f(6.0, 0.0, 1e6, "1/m", "terminal distance-to-goal along the path")
    w_attitude: float = _f(8.0, 0.0, 1e6, "1/rad^2", "squared roll and pitch")
    rollover_limit: float = _f(0.6, 0.05, 1.5, "rad", "|roll| or |pitch| above this is a crash")
    crash_cost: float = _f(1e4, 0.0, 1e9, "", "cost added per step past a hard limit")
    w_unknown: float = _f(2.0, 0.0, 1e6, "1/m", "per metre driven over cells the map does not know (or too uncertain); "
                          "below w_progress (checked), so driving on into unseen ground beats standing still")
    goal_radius: float = _f(0.1, 0.0, 10.0, "m", "a rollout this close to the path's end has arrived: its later steps cost nothing")
    max_step_height: float = _f(0.08, 0.0, 2.0, "m", "untraversable above this: a wheel contact this far off the plane "
                                "of the other three (4 |twist|), or a jump of the ground this high along a wheel's track")
    w_control: float = _f(0.05, 0.0, 1e6, "", "squared change of the command between steps")


@dataclass(frozen=True)
class SimConfig:
    """The closed-loop simulation (the stand-in for the robot)."""

    course: str = _f("default", doc="course name or a course file path")
    seed: int = _f(0, 0, 2**31 - 1, "", "course and world seed")
    timestep: float = _f(0.002, 1e-4, 0.02, "s", "physics step")
    pose_rate_hz: float = _f(50.0, 1.0, 1000.0, "Hz", "ground-truth pose rate (motion capture)")
    camera_rate_hz: float = _f(10.0, 0.1, 100.0, "Hz", "depth camera rate")
    camera_width: int = _f(64, 4, 4096, "px", "depth image width")
    camera_height: int = _f(48, 4, 4096, "px", "depth image height")
    camera_fov: float = _f(75.0, 10.0, 170.0, "deg", "horizontal field of view (Azure Kinect NFOV)")
    camera_max_range: float = _f(4.0, 0.1, 50.0, "m", "depth range")
    max_time: float = _f(60.0, 1.0, 3600.0, "s", "give up after this much simulated time")
    goal_tolerance: float = _f(0.35, 0.01, 10.0, "m", "goal reached within this distance")
    stuck_time: float = _f(4.0, 0.5, 600.0, "s", "stuck when it moved < stuck_distance in this time")
    stuck_distance: float = _f(0.1, 0.0, 10.0, "m", "see stuck_time")
    rollover_angle: float = _f(1.2, 0.1, 3.1, "rad", "|roll| or |pitch| above this is a rollover")
    # depth-camera mount on the chassis (Azure Kinect on the paper's robots: front of the roof,
    # tilted down so the ground is seen from about 0.4 m to 3 m ahead)
    camera_pitch: float = _f(20.0, -10.0, 80.0, "deg", "camera tilt below the chassis x axis")
    camera_offset_x: float = _f(0.2, -1.0, 1.0, "m", "camera ahead of the body origin (body x)")
    camera_offset_z: float = _f(0.2, -0.5, 1.0, "m", "camera above the body origin (body z)")
    settle_time: float = _f(0.4, 0.0, 5.0, "s", "physics run at reset so the suspension is loaded")
    # depth noise of a time-of-flight camera: axial std sigma(d) = base + quadratic * d^2 (the
    # form of Fankhauser et al. 2015, Kinect v2; Azure Kinect DK spec: random error <= 17 mm std,
    # reached here at the 4 m range limit: 1 mm + 0.001 * 16 = 17 mm); both 0 turn it off
    depth_noise_base: float = _f(0.001, 0.0, 1.0, "m", "depth noise std at zero range")
    depth_noise_quadratic: float = _f(0.001, 0.0, 1.0, "1/m", "depth noise std growth per m^2 of depth")
    # colour of the RGB-D camera (World.rgbd_frame): ground textures per terrain class and the
    # sensor noise (about 2.5 / 255 std, the read and shot noise of a daylight CMOS frame)
    texture_root: str = _f("", doc='Verti-Bench data folder whose textures/ photos colour the ground; "" = '
                           'seeded procedural textures')
    rgb_noise: float = _f(0.01, 0.0, 0.5, "", "RGB noise std per channel, in units of full scale (0 = off)")
    latency: str = _f("on", doc='"on": a command reaches the car only after the planner\'s compute latency '
                      '(measured, or the ado.latency_profile figure, plus the orchestrator\'s own time) and a '
                      'cycle longer than the control period delays the next; "off": applied at the cycle start')


@dataclass(frozen=True)
class AdoConfig:
    """Adaptive Dynamics Orchestration (paper Sec. IV): competence EMAs, selection score, safety.

    The score of model i is ``J_i = alpha E_i + beta V_i + gamma C_i`` (reactive, Sec. IV-A) or its
    cluster-weighted form (Eq. 3), with E in [m + rad] (the discounted error e of
    :mod:`ado_warp.evaluation`), V in [(m + rad)^2] and C in [ms]; the weights' units make J a pure
    number. The paper's search grid (Table I) is alpha in [0, 1], beta in [0, 3], gamma in [0, 1].
    ``latency_profile`` is "measured" (C from timings on this device) or a platform profile name of
    :data:`ado_warp.orchestrator.LATENCY_PROFILES` (checked when the orchestrator is built).
    """

    alpha: float = _f(1.0, 0.0, 1e6, "1/(m+rad)", "weight of the error E in J (accuracy)")
    beta: float = _f(3.0, 0.0, 1e6, "1/(m+rad)^2", "weight of the variance V in J (uncertainty; 3 from the "
                     "sweep of four drives recorded after the unseen-contact fix, README)")
    gamma: float = _f(0.01, 0.0, 1e6, "1/ms", "weight of the inference time C in J (efficiency)")
    eta: float = _f(0.05, 1e-6, 1.0, "", "learning rate of the E and V moving averages (Eqs. 1-2)")
    latency_eta: float = _f(0.1, 1e-6, 1.0, "", "learning rate of the inference-time average C "
                            "(the first timing of a model sets C)")
    window_steps: int = _f(30, 1, 1000, "steps", "N, model steps per counterfactual window (the horizon H)")
    lam: float = _f(0.9, 1e-3, 1.0, "", "lambda, discount per model step of the open-loop error e")
    inactive_rate_hz: float = _f(5.0, 0.01, 1000.0, "Hz", "evaluation rate of the inactive models "
                                 "(the active one is evaluated at the control rate)")
    latency_profile: str = _f("measured", doc='"measured" (time the models on this device) or a platform '
                              'profile, e.g. "orin_nx" (the paper\'s Jetson Orin NX figures)')
    budget_ms: float = _f(20.0, 0.01, 1e5, "ms", "control period budget: a model whose inference time C "
                          "exceeds it is replaced by the fastest one that meets it (20 ms = 50 Hz)")
    switch_margin: float = _f(0.1, 0.0, 10.0, "", "hysteresis: the active model stays while its J is within this "
                              "fraction of the minimum J (0 = always the argmin, as in the paper; 0.1 from the "
                              "sweep of four recorded drives and closed loops, README)")
    context_radius: float = _f(0.25, 0.0, 5.0, "m", "proactive: a point's terrain context is the mean P(k|xi) of "
                               "the seen map cells within this radius (an 8 px patch at 1-2 m covers 0.2-0.4 m)")
    future_discount: float = _f(0.9, 1e-3, 1.0, "", "proactive: weight lambda^j of the nominal's step j in "
                                "P(k | xi_future) (0.9 = the discount of the replay error e; 1 = every step alike)")
    cluster_prior: float = _f(20.0, 0.0, 1e6, "windows", "proactive: a cluster's E and V are shrunk towards the "
                              "model's competence over every cluster of the run (and that towards the all-terrain "
                              "column; the all-terrain column itself in the cluster's share of its recent windows) "
                              "with this many windows' weight (20 = 1 / eta, the EMA's memory; 0 = the "
                              "paper's Eq. 3 as written)")
    cluster_eta: float = _f(0.002, 0.0, 1.0, "", "proactive: learning rate of the terrain clusters' E and V "
                            "(the competence map): their weighted running mean until 1 / cluster_eta windows' "
                            "weight, then an EMA at this rate (0.002: the last ~10 s of a cluster's windows at "
                            "50 Hz, against eta's 0.4 s); 0 = eta for every column, the paper's single rate")
    initial_error: float = _f(0.0, 0.0, 1e6, "m+rad", "E of every model and cluster before any evidence")
    initial_variance: float = _f(0.0, 0.0, 1e6, "(m+rad)^2", "V of every model and cluster before any evidence")


@dataclass(frozen=True)
class Config:
    """All settings of a run."""

    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    map: MapConfig = field(default_factory=MapConfig)
    mppi: MPPIConfig = field(default_factory=MPPIConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    ado: AdoConfig = field(default_factory=AdoConfig)


_SECTION_TYPES = {"vehicle": VehicleConfig, "map": MapConfig, "mppi": MPPIConfig, "sim": SimConfig, "ado": AdoConfig}


def _check_value(section: str, f: dataclasses.Field, value: Any) -> Any:
    """Type- and range-check one value; return it converted to the field's type."""
    name = f"{section}.{f.name}"
    default = f.default
    if isinstance(value, bool):
        raise ConfigError(f"{name} = {value!r}: expected {type(default).__name__}, not a boolean")
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"{name} = {value!r}: expected a string")
        return value
    if isinstance(default, int):
        if not isinstance(value, int):
            raise ConfigError(f"{name} = {value!r}: expected an integer")
    elif isinstance(default, float):
        if not isinstance(value, (int, float)):
            raise ConfigError(f"{name} = {value!r}: expected a number")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{name} = {value!r}: must be finite")
    lo, hi, unit = f.metadata.get("lo"), f.metadata.get("hi"), f.metadata.get("unit", "")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise ConfigError(f"{name} = {value!r} is out of range [{lo}, {hi}] {unit}".rstrip())
    return value


def make_section(section: str, values: dict[str, Any] | None = None, base: Any = None):
    """Build one validated section from a dict of overrides.

    Args:
        section: "vehicle", "map", "mppi", "sim" or "ado".
        values: field overrides; unknown keys raise :class:`ConfigError`.
        base: section object whose values are the starting point (defaults if None).
    """
    cls = _SECTION_TYPES.get(section)
    if cls is None:
        raise ConfigError(f"unknown config section [{section}]; known: {sorted(_SECTION_TYPES)}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    current = {n: getattr(base, n) for n in fields} if base is not None else {}
    for key, value in (values or {}).items():
        if key not in fields:
            raise ConfigError(f"unknown setting {section}.{key}; known: {sorted(fields)}")
        current[key] = value
    checked = {k: _check_value(section, fields[k], v) for k, v in current.items()}
    obj = cls(**checked)
    _check_section(section, obj)
    return obj


def _check_section(section: str, obj: Any) -> None:
    """Checks that involve more than one field."""
    if section == "map":
        cells = obj.size / obj.resolution
        if cells > 4096:
            raise ConfigError(f"map.size / map.resolution = {cells:.0f} cells per side; at most 4096")
    if section == "vehicle" and obj.wheelbase > obj.length:
        raise ConfigError(f"vehicle.wheelbase = {obj.wheelbase} is longer than vehicle.length = {obj.length}")
    if section == "mppi":
        if obj.ess_min > obj.ess_max:
            raise ConfigError(f"mppi.ess_min = {obj.ess_min} is above mppi.ess_max = {obj.ess_max}")
        if not obj.temperature_min <= obj.temperature <= obj.temperature_max:
            raise ConfigError(f"mppi.temperature = {obj.temperature} is outside [mppi.temperature_min, mppi.temperature_max]"
                              f" = [{obj.temperature_min}, {obj.temperature_max}]")
        if obj.w_unknown >= obj.w_progress and obj.w_unknown > 0:
            raise ConfigError(f"mppi.w_unknown = {obj.w_unknown} must be below mppi.w_progress = {obj.w_progress}: otherwise "
                              "standing still beats driving into ground the camera has not seen yet")
        if obj.crash_cost > 0 and obj.temperature_max > obj.crash_cost / 10:
            raise ConfigError(f"mppi.temperature_max = {obj.temperature_max} is above mppi.crash_cost / 10 = {obj.crash_cost / 10}:"
                              " a crashing sample would keep a weight above e^-10 of the best")
    if section == "ado":
        if obj.alpha == 0.0 and obj.beta == 0.0 and obj.gamma == 0.0:
            raise ConfigError("ado.alpha = ado.beta = ado.gamma = 0: the score J would be 0 for every model; "
                              "give at least one weight")
        if not obj.latency_profile:
            raise ConfigError("ado.latency_profile = '': expected \"measured\" or a platform profile name")


def rollout_reach(mppi: MPPIConfig) -> float:
    """Distance [m] a rollout covers at the target speed: ``target_speed * horizon * dt``."""
    return mppi.target_speed * mppi.horizon * mppi.dt


def check_map_reach(map_cfg: MapConfig, mppi: MPPIConfig) -> None:
    """Raise :class:`ConfigError` unless half the map window covers the rollouts' reach at the target speed.

    Beyond the window the lookups report unknown ground, so a shorter window would make the
    critics see "unknown" where the map could have remembered terrain.
    """
    reach = rollout_reach(mppi)
    if map_cfg.size / 2 < reach:
        raise ConfigError(f"map.size = {map_cfg.size} m: half of it must cover the rollouts' reach at the target speed, "
                          f"mppi.target_speed * mppi.horizon * mppi.dt = {reach:.2f} m; use map.size >= {2 * reach:.2f}")


def make_config(**sections: dict[str, Any]) -> Config:
    """Build a validated :class:`Config` from per-section dicts, e.g. ``make_config(mppi={"samples": 64})``."""
    for name in sections:
        if name not in _SECTION_TYPES:
            raise ConfigError(f"unknown config section [{name}]; known: {sorted(_SECTION_TYPES)}")
    cfg = Config(**{name: make_section(name, sections.get(name)) for name in _SECTION_TYPES})
    check_map_reach(cfg.map, cfg.mppi)
    return cfg


def replace_in(cfg: Config, section: str, **values: Any) -> Config:
    """Copy of ``cfg`` with some fields of one section changed (validated)."""
    new = make_section(section, values, base=getattr(cfg, section))
    cfg = dataclasses.replace(cfg, **{section: new})
    check_map_reach(cfg.map, cfg.mppi)
    return cfg


def load_config(path: str | Path | None = None) -> Config:
    """Load and validate settings from a TOML file (None: the built-in defaults).

    Sections and fields missing from the file keep their defaults.

    Raises:
        FileNotFoundError: the file does not exist (the message names the path).
        ConfigError: a table, key or value is invalid (the message names it).
    """
    if path is None:
        return Config()
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config file not found: {path}")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    for key, value in data.items():
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: top-level key {key!r} must be a [table]; known: {sorted(_SECTION_TYPES)}")
    return make_config(**data)


def config_to_dict(cfg: Config) -> dict[str, dict[str, Any]]:
    """Plain nested dict of a config (for logs)."""
    return dataclasses.asdict(cfg)
