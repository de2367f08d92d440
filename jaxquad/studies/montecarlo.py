"""Monte Carlo robustness studies: controllers x N random draws, chunked, sharded, resumable.

A *study* is a scenario, a list of controllers (each with optional gains) and N draws.  Draw `i`
is reproducible from (seed, i) alone: its key is `fold_in(key(seed), i)`, split into the keys of

  * the disturbance draw (`scenario.disturbance.sample`),
  * the vehicle-parameter errors (mass, inertia per axis, arm, thrust and torque coefficients,
    motor lag; +- uniform fractions or relative normal std),
  * the sensing (position / velocity / attitude / body-rate noise at every control step and a
    control latency in whole control steps, or the sensing chain's own table: its delays,
    biases and noise stream),
  * the initial-state offsets (position, attitude; uniform per axis),

so a study draws the same random inputs whatever its chunk size, device count or interruption
(bit for bit), and a resumed study writes the same bytes as an uninterrupted one.  Another
chunk size or device count can change a block's width and with it XLA's float rounding: the
metrics then agree to float32 rounding, which a chaotic run (rotors saturated at every step)
can amplify to a percent.  All controllers see the same draws (common random numbers).

    summary = run_study({"scenario": "circle", "wind": "persistent", "draws": 1000,
                         "controllers": ["st", "pd"], "uncertainty": {"mass": 0.1}})

Execution: one jitted, vmapped function per controller evaluates a chunk of draw indices (a
static chunk size; the last chunk is padded, so one compilation); the index axis is sharded
across all JAX devices (`Mesh` over a "draws" axis).  Only per-draw metrics come back, plus the
tracking-error series of the first `envelope_draws` draws (decimated to at most ~500 samples),
so memory is bounded for any N.  With `out` every completed chunk is checkpointed atomically;
`resume=True` reuses the checkpoints and gives bit-identical outputs (a checkpoint made with
another chunk size, device count, jaxlib or XLA_FLAGS is not reused: the run starts afresh).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import sys
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import jaxlib
import numpy as np

from jaxquad.io import schema as _config, files as _io
from jaxquad.io.schema import ANY, NONNEGATIVE, Key, Rule
from jaxquad.io.cache import BoundedCache
from jaxquad.io.provenance import environment, gains_record
from jaxquad.control import controllers as ctl
from jaxquad.simulation import rollout as ro
from jaxquad.simulation import scenarios as scn
from jaxquad.simulation import sensing as chain
from jaxquad.model import dynamics
from jaxquad.math import so3
from jaxquad.errors import JaxquadError, shown
from jaxquad.model import vehicles

__all__ = ["Study", "ControllerSpec", "SCHEMA", "OUTPUTS", "from_dict", "load", "run_study",
           "designed_for", "study_sensing", "UNCERTAIN", "sample_study_draw", "traced_numbers",
           "program_key", "lower_study", "add_compiled", "FlightInputs", "flight_inputs",
           "flight_controller", "flight_rollout_config", "flight_args"]

# --- configuration -----------------------------------------------------------------------------

_LATENCY = Rule("in [0, 1000]", lambda v: 0 <= v <= 1000)
# the longest latency, s: the sensing chain's longest link delay
MAX_LATENCY_S = 1.0
# The [sensing] keys of the study's own noise model; the others are the chain's table.
NOISE_KEYS = ("position", "velocity", "attitude", "rates", "latency", "latency_max")

# Uncertain vehicle parameters: config key -> VehicleParams field.
UNCERTAIN = {"mass": "mass", "inertia": "inertia", "arm": "arm",
             "thrust_coeff": "thrust_coeff", "torque_coeff": "torque_coeff",
             "motor_tau": "motor_tau"}


def _check_uncertainty(name: str, value: Any) -> dict[str, Any]:
    """An [uncertainty] value normalised: a number f -> {dist = "uniform", fraction = f}; a
    table {dist = "uniform", fraction} or {dist = "normal", std} as it is.  Normal factors are
    clipped to >= 0.05 when drawn (a parameter stays positive)."""
    if not isinstance(value, dict):
        f = _config.check_number(name, value)
        if not 0 <= f < 1:
            raise JaxquadError(f"config key {name} must be a fraction in [0, 1) (got {f})")
        return {"dist": "uniform", "fraction": f}
    dist = value.get("dist", "uniform")
    allowed = {"uniform": ("dist", "fraction"), "normal": ("dist", "std")}
    if not isinstance(dist, str) or dist not in allowed:
        raise JaxquadError(f"config key {name}.dist must be uniform or normal (got {dist!r})")
    for k in value:
        if k not in allowed[dist]:
            raise JaxquadError(f"unknown config key {name}.{k} (known for {dist}: "
                               f"{', '.join(allowed[dist])})")
    if dist == "uniform":
        f = _config.check_number(f"{name}.fraction", value.get("fraction", 0.0))
        if not 0 <= f < 1:
            raise JaxquadError(f"config key {name}.fraction must be in [0, 1) (got {f})")
        return {"dist": "uniform", "fraction": f}
    if "std" not in value:
        raise JaxquadError(f"config key {name}.std is required for a normal distribution")
    s = _config.check_number(f"{name}.std", value["std"])
    if s < 0:
        raise JaxquadError(f"config key {name}.std must be >= 0 (got {s})")
    return {"dist": "normal", "std": s}


SCHEMA: _config.Schema = {
    "": {
        "scenario": Key(str, "circle", ANY, "a preset name (jaxquad scenarios)"),
        "wind": Key(str, None, ANY, "override the preset's disturbance "
                    f"({', '.join(scn.WINDS)})", choices=scn.WINDS),
        "duration": Key(float, 30.0, Rule("in (0, 1e5] s", lambda v: 0 < v <= 1e5),
                        "seconds per flight (at least one control period)"),
        "draws": Key(int, 10000, Rule("in [1, 1e7]", lambda v: 1 <= v <= 10 ** 7),
                     "number of random draws N"),
        "seed": Key(int, 0, Rule("in [0, 2^63 - 1]", lambda v: 0 <= v <= 2 ** 63 - 1),
                    "draw i comes from fold_in(key(seed), i)"),
        "controllers": Key(list, ["st"], ANY, "names ("
                           + ", ".join(f'"{c}"' for c in ctl.CONTROLLERS)
                           + ') or tables {name, gains = "gains.json", label}'),
        "integrator": Key(str, "euler", ANY, f"{' | '.join(dynamics.INTEGRATORS)} (physics "
                          "integrator)", choices=tuple(dynamics.INTEGRATORS)),
        "dt": Key(float, 1e-3, Rule("in [1e-5, 0.1] s", lambda v: 1e-5 <= v <= 0.1),
                  "physics step, s"),
        "control_dt": Key(float, 5e-3, Rule("in [1e-5, 1] s", lambda v: 1e-5 <= v <= 1.0),
                          "control period, s (a whole multiple of dt)"),
        "chunk": Key(int, 2048, Rule("in [1, 65536]", lambda v: 1 <= v <= 65536),
                     "draws per jitted call (rounded up to a multiple of the device count)"),
        "envelope_draws": Key(int, 1000, NONNEGATIVE, "draws whose error series make the "
                              "error envelope plot (the first ones)"),
        "vehicle": Key((str, dict), vehicles.DEFAULT, ANY, "the nominal vehicle, which the "
                       "uncertainty perturbs: a preset, a vehicle TOML file (relative to the "
                       "config's folder) or a [vehicle] table (docs/vehicles.md)",
                       check=vehicles.check_vehicle_spec),
    },
    "uncertainty": {k: Key((int, float, dict), 0.0, ANY,
                           f"{k}: +- uniform fraction, or {{dist = \"normal\", std = ...}} "
                           "(relative)", check=_check_uncertainty) for k in UNCERTAIN},
    "sensing": {
        "position": Key(float, 0.0, NONNEGATIVE, "position noise std, m (per axis)"),
        "velocity": Key(float, 0.0, NONNEGATIVE, "velocity noise std, m/s (per axis)"),
        "attitude": Key(float, 0.0, chain.SCHEMA_KEYS["attitude_std"].rule,
                        "attitude noise std, rad (R exp(hat(n)))"),
        "rates": Key(float, 0.0, NONNEGATIVE, "body-rate noise std, rad/s"),
        "latency": Key(int, 0, _LATENCY, "control latency, whole control steps"),
        "latency_max": Key(int, None, _LATENCY, "if set: latency uniform in [latency, "
                           "latency_max] per draw"),
        # or the sensing chain's own table (docs/sensing.md), not mixed with the keys above
        **{k: dataclasses.replace(key, default=None, help=f"the chain's {k} (docs/sensing.md)")
           for k, key in chain.SCHEMA["sensing"].items()},
    },
    "initial": {
        "position": Key(float, 0.0, NONNEGATIVE, "initial position offset, uniform +- m per "
                        "axis"),
        "attitude": Key(float, 0.0, NONNEGATIVE, "initial attitude offset, uniform +- rad per "
                        "axis"),
    },
}


@dataclasses.dataclass(frozen=True)
class ControllerSpec:
    """One controller of a study: its `controllers.CONTROLLERS` name, the label its results go
    by, the gains file as resolved (None: the defaults) and that file's JSON object."""

    name: str
    label: str
    gains_path: str | None = None
    gains: Any = None  # the loaded gains.json object (dict) or None for the defaults


@dataclasses.dataclass(frozen=True)
class Study:
    """A validated study; `sections` maps section -> {key: value} with defaults filled."""

    sections: dict[str, dict[str, Any]]
    controllers: tuple[ControllerSpec, ...]

    def __getitem__(self, section: str) -> dict[str, Any]:
        return self.sections[section]

    @property
    def draws(self) -> int:
        """The number of draws N."""
        return self.sections[""]["draws"]

    def as_dict(self) -> dict[str, Any]:
        """The normalised configuration (JSON-able); each controller's "gains" is the path
        of its gains file as resolved (None: its defaults), not the values."""
        out = {k: v for k, v in self.sections[""].items() if k != "controllers"}
        out["controllers"] = [{"name": c.name, "label": c.label, "gains": c.gains_path}
                              for c in self.controllers]
        out.update({k: dict(v) for k, v in self.sections.items() if k})
        return out

    def fingerprint(self) -> str:
        """A hash of everything that changes the per-draw results (for checkpoints)."""
        d = self.as_dict()
        d["controllers"] = [{"name": c.name, "label": c.label, "gains": c.gains}
                            for c in self.controllers]
        d["jax"] = jax.__version__
        d["x64"] = bool(jax.config.jax_enable_x64)
        d["vehicle_params"] = _vehicle_record(self)  # a file's values, not only its path
        return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()


LABEL_MAX = 100  # characters of a controller's label


def _controller(where: str, c: Any, base_dir: Path | None) -> ControllerSpec:
    """The entry `where` ("controllers[i]") of the controllers key: a name, or a table
    {name, gains, label}; its gains file is read and checked now."""
    if isinstance(c, str):
        c = {"name": c}
    if not isinstance(c, dict):
        raise JaxquadError(f"config key {where} must be a name or a table {{name, gains, "
                           f"label}} (got {c!r})")
    for k in c:
        if k not in ("name", "gains", "label"):
            raise JaxquadError(f"unknown config key {where}.{k} (known: name, gains, label)")
    name = c.get("name")
    if not isinstance(name, str):
        raise JaxquadError(f"config key {where}.name must be a string (got {name!r})")
    if name not in ctl.CONTROLLERS:
        raise JaxquadError(f"config key {where}.name: unknown controller {name!r}; choose "
                           f"one of {', '.join(ctl.CONTROLLERS)}")
    label = c.get("label", name)
    if not isinstance(label, str) or not label:
        raise JaxquadError(f"config key {where}.label must be a non-empty string")
    # a label names draws.npz's arrays (LABEL/field) and the figures' legends: printable,
    # without the "/" that separates the names, and short (a zip entry's name is < 64 KiB)
    if len(label) > LABEL_MAX or not label.isprintable() or "/" in label:
        raise JaxquadError(f"config key {where}.label must be at most {LABEL_MAX} printable "
                           f"characters without '/' (got {label[:40]!r}"
                           f"{'...' if len(label) > 40 else ''})")
    gpath, gains = c.get("gains"), None
    if gpath is not None:
        if not isinstance(gpath, str):
            raise JaxquadError(f"config key {where}.gains must be a file path (got "
                               f"{gpath!r})")
        p = Path(gpath)
        if not p.is_absolute() and not p.exists() and base_dir is not None:
            p = base_dir / p  # relative to the config file's folder as a fallback
        gains = _io.read_json_object(p, "gains")
        ctl.gains_from_dict(ctl.make(name), gains)  # validate names and values now
        gpath = str(p)
    return ControllerSpec(name, label, gpath, gains)


def _controllers(value: list, base_dir: Path | None) -> tuple[ControllerSpec, ...]:
    """The controllers key checked: at least one, each label once."""
    if not value:
        raise JaxquadError("config key controllers must list at least one controller")
    specs = [_controller(f"controllers[{i}]", c, base_dir) for i, c in enumerate(value)]
    labels = [s.label for s in specs]
    dup = sorted({x for x in labels if labels.count(x) > 1})
    if dup:
        raise JaxquadError(f"config key controllers: label {dup[0]!r} appears twice (give "
                           "each a distinct label)")
    return tuple(specs)


def from_dict(data: dict[str, Any], base_dir: str | os.PathLike | None = None) -> Study:
    """Validate a parsed TOML document (or the same as a Python dict).

    Args:
      data: the study's keys (`SCHEMA`), or a `Study` (returned as it is).
      base_dir: where a controller's relative gains path is looked for when it is not found
        relative to the working folder (`load`: the config file's folder).

    Raises:
      JaxquadError: a mistake, in one line naming the key.
    """
    if isinstance(data, Study):
        return data
    sections = _config.validate(data, SCHEMA)
    top = sections[""]
    scn.get(top["scenario"])  # unknown scenario -> JaxquadError naming the choices
    sen = sections["sensing"]
    if sen["latency_max"] is not None and sen["latency_max"] < sen["latency"]:
        raise JaxquadError(f"config key sensing.latency_max ({sen['latency_max']}) must be >= "
                           f"sensing.latency ({sen['latency']})")
    chain_keys = [k for k in chain.SCHEMA["sensing"] if sen[k] is not None]
    noise_keys = [k for k in NOISE_KEYS if sen[k] != SCHEMA["sensing"][k].default]
    if chain_keys and noise_keys:
        raise JaxquadError(f"config keys sensing.{noise_keys[0]} and sensing.{chain_keys[0]}: "
                           "[sensing] takes the study's noise keys ("
                           + ", ".join(NOISE_KEYS) + ") or the sensing chain's table "
                           "(docs/sensing.md), not both")
    lmax = sen["latency"] if sen["latency_max"] is None else sen["latency_max"]
    if lmax * top["control_dt"] > MAX_LATENCY_S:
        name = "latency" if sen["latency_max"] is None else "latency_max"
        raise JaxquadError(f"config key sensing.{name} ({lmax} control steps of "
                           f"{top['control_dt']} s) must be at most {MAX_LATENCY_S:g} s of "
                           "delay")
    # the vehicle read now, a file by its path as resolved (relative: to `base_dir` too)
    top["vehicle"] = vehicles.resolve_vehicle(top["vehicle"], base_dir)[1]
    if top["duration"] < top["control_dt"]:
        raise JaxquadError(f"config key duration ({top['duration']} s) must be at least one "
                           f"control period (control_dt = {top['control_dt']} s)")
    cfg_probe = dict(_rollout_cfg_args(top), sensing=_chain_table(sections))
    ro.RolloutConfig(scn.get(top["scenario"], wind=top["wind"], duration=top["duration"]),
                     ctl.make("st"), **cfg_probe)  # dt / control_dt / integrator / rates
    base = Path(base_dir) if base_dir is not None else None
    specs = _controllers(top["controllers"], base)
    return Study(sections, specs)


def load(path: str | os.PathLike, vehicle: str | None = None) -> Study:
    """Read and validate a TOML file.

    Args:
      path: the study's config file.
      vehicle: a preset name or vehicle file (relative to the working folder) that replaces
        the config's `vehicle` key (the command line's --vehicle); None: the config's.
    """
    data = _config.read_toml(path)
    if vehicle is not None:  # found from the working folder, not the config's
        data["vehicle"] = vehicles.resolve_vehicle(vehicle)[1]
    return from_dict(data, base_dir=Path(path).resolve().parent)


def _rollout_cfg_args(top: dict) -> dict:
    """The `RolloutConfig` keywords the study's top-level keys set."""
    return dict(dt=top["dt"], control_dt=top["control_dt"], integrator=top["integrator"])


# --- the controller's model of the vehicle ------------------------------------------------------


def designed_for(con: ctl.Controller, model: Any) -> ctl.Controller:
    """`con` designed for the vehicle `model` (`VehicleParams`) whatever vehicle it flies: its
    init and update see `model` in place of the flown parameters (a vehicle-parameter error
    is an error the controller does not know about).  Same gains as `con`."""

    def init(gains, params, state, ref):
        return con.init(gains, model, state, ref)

    def update(gains, params, cs, state, ref, dt):
        return con.update(gains, model, cs, state, ref, dt)

    return ctl.Controller(init, update, con.default_gains, con.name, con.heading)


def _chain_table(sections) -> chain.Sensing | None:
    """The `Sensing` of a [sensing] table written with the chain's keys (a `Study` or its
    validated sections); None where it uses the study's noise keys or none."""
    sen = sections["sensing"]
    table = {k: sen[k] for k in chain.SCHEMA["sensing"] if sen[k] is not None}
    return chain.from_table(table) if table else None


def study_sensing(study: Study) -> chain.Sensing | None:
    """The sensing chain (`jaxquad.simulation.sensing`) of the study's [sensing] table: the
    noise of every control step on the sensed position, velocity, attitude (R exp(hat(n)))
    and body rates, the controller reading the measurements (estimator "none"), and a latency
    of whole control steps as the rotor-command link's delay (each draw's own, in
    [latency, latency_max]).  A table written with the chain's keys (a `preset` and the keys
    of docs/sensing.md) is that chain as it is.  None: the study senses the true state."""
    table = _chain_table(study)
    if table is not None:
        return chain.resolve(table)
    noise, lmax, std = _sensing_static(study)
    if not any(noise) and lmax == 0:
        return None
    T = study[""]["control_dt"]
    return chain.Sensing(position_std=std[0], velocity_std=std[1] if noise[1] else None,
                       attitude_std=std[2], gyro_std=std[3],
                       command_delay_max_ms=lmax * T * 1e3 if lmax > 0 else None)


# --- draws -------------------------------------------------------------------------------------


class DrawInfo(NamedTuple):
    """The random quantities of one draw (what draws.npz records besides the metrics)."""

    factors: dict      # uncertain parameter -> factor ((3,) for inertia)
    latency: Any       # () int32
    p0_offset: Any     # (3,) m
    att0_offset: Any   # (3,) rad


def _factor(key, spec: dict, value, shape, dtype):
    """1 +- a uniform fraction, or 1 + std N(0, 1) clipped to >= 0.05; `value` (the fraction
    or std) may be traced, whether it is zero is static."""
    if spec["dist"] == "uniform":
        if spec["fraction"] == 0:
            return jnp.ones(shape, dtype)
        return 1.0 + value * jax.random.uniform(key, shape, dtype, -1.0, 1.0)
    if spec["std"] == 0:
        return jnp.ones(shape, dtype)
    return jnp.maximum(1.0 + value * jax.random.normal(key, shape, dtype), 0.05)


def traced_numbers(study: Study) -> dict:
    """The study's numbers that do not change the compiled program: the chunk program takes
    them as traced arguments, so that a study that differs only in these (the seed, an
    uncertainty fraction or std, a noise std, the latency range, the initial offsets) reuses
    the compilation.

    Returns:
      {"seed": (2,) uint32 (the key's data), "unc": {parameter: () fraction or std}, "latency": (2,) int32 [lo,
      hi + 1), "initial": (2,) position (m) and attitude (rad) offsets, "std": (4,) noise std}.
    """
    unc, sen, ini = study["uncertainty"], study["sensing"], study["initial"]
    dtype = jnp.zeros(()).dtype
    lo = sen["latency"]
    hi = lo if sen["latency_max"] is None else sen["latency_max"]
    return {
        # key(seed)'s data as two 32-bit words (high, low): a traced uint32 pair holds every
        # 64-bit seed, where a traced integer would be 32 bits wide without x64
        "seed": np.asarray([study[""]["seed"] >> 32, study[""]["seed"] & 0xFFFFFFFF], np.uint32),
        "unc": {k: np.asarray(v.get("fraction", v.get("std")), dtype) for k, v in unc.items()},
        "latency": np.asarray([lo, hi + 1], np.int32),
        "initial": np.asarray([ini["position"], ini["attitude"]], dtype),
        "std": np.asarray([sen[k] for k in ("position", "velocity", "attitude", "rates")],
                          dtype),
    }


def program_key(study: Study) -> str:
    """A hash of what the compiled chunk programs depend on besides the controller (everything
    but the `traced_numbers`, the draw count, the chunking and the controllers): two studies
    with the same key share one compilation per controller name and gains shape, whatever
    the gains' values."""
    d = study.as_dict()
    for k in ("seed", "draws", "chunk", "envelope_draws"):
        d.pop(k)
    d["uncertainty"] = {k: (v["dist"], v.get("fraction", v.get("std")) > 0)
                        for k, v in study["uncertainty"].items()}
    noise, lmax, _ = _sensing_static(study)
    table = _chain_table(study)
    d["sensing"] = (noise, lmax, None if table is None else table.as_dict())
    d["initial"] = {k: v > 0 for k, v in study["initial"].items()}
    # the controllers are not in it: each one's chunk program is keyed by its name and the
    # shapes of its gains (`_gains_signature`), the gains' values being an argument
    d.pop("controllers", None)
    # the float width too: a float32 program cannot run the same study under x64
    d["x64"] = bool(jax.config.jax_enable_x64)
    d["vehicle_params"] = _vehicle_record(study)  # compiled in as constants
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()


def sample_study_draw(study: Study, index, numbers: dict | None = None):
    """The random inputs of draw `index` of a study (pure; vmap over indices).

    Args:
      study: the study.
      index: () int32, the draw index i (its key is fold_in(key(seed), i)).
      numbers: `traced_numbers(study)` (None: computed here, as constants).

    Returns:
      (the disturbance draw, `DrawInfo`, the PRNG key of the sensing noise).
    """
    nums = traced_numbers(study) if numbers is None else numbers
    unc = study["uncertainty"]
    dtype = jnp.zeros(()).dtype
    sc = _scenario(study)
    key = jax.random.fold_in(jax.random.wrap_key_data(nums["seed"]), index)
    k_dist, k_par, k_sen, k_lat, k_ini = jax.random.split(key, 5)
    pk = jax.random.split(k_par, len(UNCERTAIN))
    factors = {name: _factor(pk[i], unc[name], nums["unc"][name],
                             (3,) if name == "inertia" else (), dtype)
               for i, name in enumerate(UNCERTAIN)}
    _, lmax, _ = _sensing_static(study)
    latency = (jax.random.randint(k_lat, (), nums["latency"][0], nums["latency"][1], jnp.int32)
               if lmax > 0 else jnp.zeros((), jnp.int32))
    ka, kb = jax.random.split(k_ini)
    p0 = nums["initial"][0] * jax.random.uniform(ka, (3,), dtype, -1.0, 1.0)
    a0 = nums["initial"][1] * jax.random.uniform(kb, (3,), dtype, -1.0, 1.0)
    return sc.disturbance.sample(k_dist), DrawInfo(factors, latency, p0, a0), k_sen


def _scenario(study: Study):
    top = study[""]
    return scn.get(top["scenario"], wind=top["wind"], duration=top["duration"])


def _nominal_params(study: Study):
    return vehicles.load_vehicle(study[""]["vehicle"]).astype(jnp.zeros(()).dtype)


def _vehicle_record(study: Study) -> dict:
    return vehicles.vehicle_record(vehicles.load_vehicle(study[""]["vehicle"]))


def _gains(study: Study, spec: ControllerSpec):
    """A controller's gains: its defaults for the nominal vehicle (`controllers.vehicle_gains`),
    or its gains file's values with those for the gains it leaves out."""
    con = ctl.make(spec.name)
    base = ctl.vehicle_gains(con, vehicles.load_vehicle(study[""]["vehicle"]),
                             study[""]["control_dt"])
    return base if spec.gains is None else ctl.gains_from_dict(con, spec.gains, base)


def _perturb(base, factors: dict):
    s = factors["inertia"]
    # J_ij sqrt(s_i s_j): per-axis scaling, stays SPD; `scaled` keeps the vehicle's exact
    # zeros (its `structure`) under jit
    return base.scaled(mass=factors["mass"], inertia=jnp.sqrt(jnp.outer(s, s)),
                       arm=factors["arm"], thrust_coeff=factors["thrust_coeff"],
                       torque_coeff=factors["torque_coeff"], motor_tau=factors["motor_tau"])


def _sensing_static(study: Study):
    sen = study["sensing"]
    noise = tuple(sen[k] > 0 for k in ("position", "velocity", "attitude", "rates"))
    lmax = sen["latency"] if sen["latency_max"] is None else sen["latency_max"]
    std = (sen["position"], sen["velocity"], sen["attitude"], sen["rates"])
    return noise, int(lmax), std


def _has_param_errors(study: Study) -> bool:
    return any(spec.get("fraction", 0.0) > 0 or spec.get("std", 0.0) > 0
               for spec in study["uncertainty"].values())


def _stride(n_control: int) -> int:
    return max(1, -(-n_control // 500))


def _t_series(study: Study) -> np.ndarray:
    """Times (s) of the decimated error series."""
    top = study[""]
    n = int(round(top["duration"] / top["control_dt"]))
    return np.arange(n)[::_stride(n)] * top["control_dt"]


class FlightInputs(NamedTuple):
    """The random inputs of a study's flights, as the rollout takes them (`flight_inputs`;
    under vmap every leaf has a leading draws axis).

    draw: the rollout's draw: the disturbance draw, or with sensing (`study_sensing`) a
    `sensing.SensedDraw` of it and the flight's `sensing.SensingDraw`; params: the perturbed
    `VehicleParams` (None: the study has no parameter errors, every flight flies the nominal
    vehicle); x0: the initial `State` (None: no initial offsets, the scenario's); info: the
    `DrawInfo`.
    """

    draw: Any
    params: Any
    x0: Any
    info: DrawInfo


def flight_inputs(study: Study, name: str, index, numbers: dict | None = None
                  ) -> FlightInputs:
    """The inputs of the flight of draw `index` with the controller `name` (pure; vmap over
    indices): `sample_study_draw` turned into what the rollout takes.  Parts the study leaves
    off are None (statically), so a study without errors runs exactly the plain rollout.

    Args:
      study: the study (its uncertainty, sensing and initial tables).
      name: the controller's `controllers.CONTROLLERS` name (its heading sets the initial
        attitude).
      index: () int32 draw index.
      numbers: `traced_numbers(study)`, or the same with another "seed" (key data).
    """
    nums = traced_numbers(study) if numbers is None else numbers
    sc = _scenario(study)
    mismatch = _has_param_errors(study)
    ini = study["initial"]
    dtype = jnp.zeros(()).dtype
    base = _nominal_params(study)
    draw, info, k_sen = sample_study_draw(study, index, nums)
    params = _perturb(base, info.factors) if mismatch else base
    x0 = None
    if ini["position"] > 0 or ini["attitude"] > 0:
        x0 = ro.initial_state(sc, params, dtype, ctl.make(name).heading)
        if ini["position"] > 0:
            x0 = x0._replace(p=x0.p + info.p0_offset)
        if ini["attitude"] > 0:
            x0 = x0._replace(R=so3.matmul(x0.R, so3.exp(info.att0_offset)))
    spec = study_sensing(study)
    if spec is not None:
        s = chain.sample(spec, k_sen, dtype)
        if _chain_table(study) is None:
            # the study's noise keys: the settings are the traced numbers (one program for
            # every std), the command link's delay the draw's whole number of control steps
            std = jnp.asarray(nums["std"], dtype)
            noise = s.noise._replace(position=std[0], velocity=std[1], attitude=std[2],
                                     gyro=std[3])
            z = jnp.zeros((), dtype)
            delay = jnp.stack([z, z, info.latency.astype(dtype) * study[""]["control_dt"]])
            s = s._replace(noise=noise, delay=delay)
        draw = chain.SensedDraw(draw, s)
    return FlightInputs(draw, params if mismatch else None, x0, info)


def flight_controller(study: Study, name: str) -> ctl.Controller:
    """The controller `name` as the study flies it: designed for the nominal vehicle
    (`designed_for`) where the study has parameter errors, else the plain controller.  What it
    reads is the rollout's sensing (`study_sensing`).  Its gains come from `flight_args`."""
    inner = ctl.make(name)
    if _has_param_errors(study):
        return designed_for(inner, _nominal_params(study))
    return inner


def flight_rollout_config(study: Study, name: str, **kwargs) -> ro.RolloutConfig:
    """The `RolloutConfig` of the study's flights with controller `name`: its scenario, dt,
    control_dt and integrator, `flight_controller` and `study_sensing`; `kwargs` set the
    other fields (log, adjoint)."""
    top = study[""]
    args = dict(_rollout_cfg_args(top), sensing=study_sensing(study))
    args.update(kwargs)
    return ro.RolloutConfig(_scenario(study), flight_controller(study, name), **args)


def flight_args(study: Study, gains, inputs: FlightInputs):
    """The `rollout.rollout_batch` arguments of a batch of a study's flights.

    Args:
      study: the study.
      gains: the controller's gains (one set for every flight; may be traced).
      inputs: `flight_inputs` of the flights, with a leading draws axis B (they carry the
        traced numbers).

    Returns:
      (gains, params, (gains axis, params axis), initial states or None):
      `rollout_batch(flight_rollout_config(...), g, params, inputs.draw, axes, x0)` flies
      them.
    """
    mismatch = _has_param_errors(study)
    params = inputs.params if mismatch else _nominal_params(study)
    return gains, params, (None, 0 if mismatch else None), inputs.x0


def _make_chunk_fn(study: Study, name: str, sharding, envelope: bool):
    """A jitted function: (numbers, gains, draw indices (chunk,)) -> per-draw results (dict of
    arrays) of controller `name` flying with those gains; with `envelope` also each draw's
    decimated error series (a logged rollout, of which XLA keeps only the position error)."""
    cfg = flight_rollout_config(study, name, log=envelope)
    stride = _stride(cfg.n_control)

    def fn(nums, gains, indices):
        inputs = jax.vmap(lambda i: flight_inputs(study, name, i, nums))(indices)
        g, params, axes, x0 = flight_args(study, gains, inputs)
        res = ro.rollout_batch(cfg, g, params, inputs.draw, axes, x0)
        info = inputs.info
        m = res.metrics
        out = {"rmse_m": m.rmse_m, "max_abs_error_m": m.max_abs_error_m,
               "max_error_m": jnp.max(m.max_abs_error_m, axis=-1),
               "attitude_error_mean": m.attitude_error_mean, "effort_N2": m.effort,
               "chattering_index": m.chattering_index,
               "saturation_fraction": m.saturation_fraction,
               "failed": m.failed, "fail_time": m.fail_time}
        if envelope:
            e = jnp.linalg.norm(res.log.p - res.log.ref.p, axis=-1)  # (B, steps)
            out["error_series"] = e[:, ::stride]
        out["param"] = dict(info.factors)
        out["latency"] = info.latency
        out["p0_offset"] = info.p0_offset
        out["att0_offset"] = info.att0_offset
        return out

    fn = jax.jit(fn, out_shardings=sharding)
    return fn, _t_series(study)


_FN_CACHE: BoundedCache = BoundedCache(16)


def _gains_signature(gains) -> tuple:
    """What a controller's chunk program depends on in its gains: their tree and leaf shapes
    and dtypes (scalar and per-axis gains are different programs), not their values."""
    leaves, tree = jax.tree_util.tree_flatten(gains)
    return str(tree), tuple((np.shape(x), str(jnp.asarray(x).dtype)) for x in leaves)


def _program_id(study: Study, j: int, gains, sharding, envelope: bool) -> tuple:
    return (program_key(study), study.controllers[j].name, _gains_signature(gains), sharding,
            envelope)


def _chunk_fn(study: Study, j: int, gains, sharding, envelope: bool):
    """`_make_chunk_fn` for controller j, cached per (study structure, controller name, gains
    shapes, sharding): a rerun (a resume, a notebook changing a fraction, the seed or the
    gains) and another controller of the same kind (a tuner's initial and tuned gains) reuse
    the compiled function."""
    return _FN_CACHE.get_or_make(_program_id(study, j, gains, sharding, envelope),
                                 lambda: _make_chunk_fn(study, study.controllers[j].name,
                                                        sharding, envelope))


_EXE_CACHE: BoundedCache = BoundedCache(16)


class _Plan(NamedTuple):
    """How a run of a study is laid out: draws per chunk as run `c`, `n_chunks`, the first
    `env_chunks` chunks logging the error series, the traced numbers and each controller's
    gains (the chunk programs' arguments besides the draw indices)."""

    sharding: Any
    ndev: int
    asked: int
    c: int
    n_chunks: int
    env_chunks: int
    nums: dict
    gains: list


def _plan(study: Study, chunk: int | None) -> _Plan:
    top = study[""]
    n = top["draws"]
    sharding, ndev = _mesh_sharding()
    if chunk is not None:  # the override meets the config key's rule (0 fell back to it)
        _config.check_value(SCHEMA, "", "chunk", chunk)
    asked = top["chunk"] if chunk is None else chunk
    c, n_chunks = _chunking(n, asked, ndev)
    env_chunks = -(-min(top["envelope_draws"], n) // c)  # the first chunks log the errors
    # When a chunk's logged positions are small (c x steps x 3 floats <= 256 MB), every chunk
    # runs the logging program and the other one is never built: one trace and compilation
    # fewer for a per-step store.
    steps = int(round(top["duration"] / top["control_dt"]))
    if env_chunks and c * steps * 12 <= 256e6:
        env_chunks = n_chunks
    return _Plan(sharding, ndev, asked, c, n_chunks, env_chunks, traced_numbers(study),
                 [_gains(study, spec) for spec in study.controllers])


def _lowered(study: Study, plan: _Plan, kinds) -> tuple[dict, dict]:
    """({(controller index, envelope): program id}, {program id: lowered program} for those
    not compiled yet): controllers of one kind and gains shape share one program."""
    idx = _indices(0, plan.c, plan.sharding)
    keys, jobs = {}, {}
    for j in range(len(study.controllers)):
        for env in kinds:
            key = _program_id(study, j, plan.gains[j], plan.sharding, env) + (idx.shape,)
            keys[(j, env)] = key
            if key not in _EXE_CACHE and key not in jobs:
                fn = _chunk_fn(study, j, plan.gains[j], plan.sharding, env)[0]
                jobs[key] = fn.lower(plan.nums, plan.gains[j], idx)
    return keys, jobs


def lower_study(study: Study | dict, chunk: int | None = None) -> dict:
    """The chunk programs that a run of `study` (from its first chunk) would compile, lowered
    and not yet compiled: {program id: `jax.stages.Lowered`}.  Compile them with
    `devices.compile_parallel` (alongside other programs) and hand the result to
    `add_compiled`; `run_study` then starts without compiling.

    Args:
      study: a `Study` or a dict of config keys (validated here).
      chunk: as in `run_study`.
    """
    study = from_dict(study) if not isinstance(study, Study) else study
    plan = _plan(study, chunk)
    kinds = sorted({i < plan.env_chunks for i in range(plan.n_chunks)})
    return _lowered(study, plan, kinds)[1]


def add_compiled(compiled: dict) -> None:
    """Keep compiled chunk programs ({program id: `jax.stages.Compiled`}, from `lower_study`'s
    ids) for the runs of this process."""
    for key, exe in compiled.items():
        _EXE_CACHE[key] = exe


def _compile(study: Study, plan: _Plan, kinds) -> dict:
    """{(controller index, envelope): compiled chunk program} for the programs a run needs."""
    from jaxquad.simulation.devices import compile_parallel

    keys, jobs = _lowered(study, plan, kinds)
    add_compiled(compile_parallel(jobs))
    return {jk: _EXE_CACHE[key] for jk, key in keys.items()}


# --- execution ---------------------------------------------------------------------------------


def _mesh_sharding():
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devices = np.array(jax.devices())
    mesh = Mesh(devices, ("draws",))
    return NamedSharding(mesh, PartitionSpec("draws")), len(devices)


def _to_host(tree):
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return jax.tree_util.tree_map(np.asarray, multihost_utils.process_allgather(tree,
                                                                                   tiled=True))
    return jax.tree_util.tree_map(np.asarray, tree)


def _indices(start: int, chunk: int, sharding):
    idx = np.arange(start, start + chunk, dtype=np.int32)
    return jax.make_array_from_callback(idx.shape, sharding, lambda s: idx[s])


def _flatten(prefix: str, tree: dict, out: dict) -> None:
    for k, v in tree.items():
        if isinstance(v, dict):
            _flatten(f"{prefix}{k}.", v, out)
        else:
            out[prefix + k] = v


def _write_npz_sorted(path, arrays: dict) -> None:
    """An .npz of `arrays` (C-ordered, entries sorted by name) whose bytes depend only on them,
    written atomically (`_io.write_npz`): a resumed study writes an uninterrupted one's bytes."""
    _io.write_npz(path, **{k: np.ascontiguousarray(arrays[k]) for k in sorted(arrays)})


OUTPUTS = ("summary.json", "draws.npz", "ecdf_rmse.png", "error_envelope.png",
           "rmse_vs_params.png")


def _chunking(n: int, asked: int, ndev: int) -> tuple[int, int]:
    """(draws per chunk as run, number of chunks) of n draws in chunks of `asked`: as many
    chunks as asked for, as little padding as possible, each a multiple of the device count
    (the draws axis is sharded)."""
    n_chunks = -(-n // asked)
    c = -(-n // n_chunks)
    c = -(-c // ndev) * ndev
    return c, -(-n // c)


def _reusable_chunks(out: Path, meta: dict, n_chunks: int, resume: bool, primary: bool
                     ) -> dict[int, dict]:
    """{chunk index: results} of the checkpoints in out/.checkpoint that `meta` says are this
    run's (with `resume`); prepares the folder for this run's checkpoints (another run's
    removed, the temporaries of a killed write too, meta.json written)."""
    ck_dir = out / ".checkpoint"
    meta_path = ck_dir / "meta.json"
    done: dict[int, dict] = {}
    if resume and meta_path.exists():
        try:
            old = json.loads(meta_path.read_text())
        except (OSError, json.JSONDecodeError):
            old = None
        if old != meta:
            print("jaxquad: the checkpoint in --out is of another study (or chunk size, "
                  "device count, jaxlib or XLA_FLAGS); starting afresh", file=sys.stderr)
        else:
            for i in range(n_chunks):
                p = ck_dir / f"chunk_{i:06d}.npz"
                if p.exists():
                    try:
                        with np.load(p) as z:
                            done[i] = {k: z[k] for k in z.files}
                    except Exception:  # a damaged file: recompute that chunk
                        pass
    if not done and ck_dir.exists() and primary:
        shutil.rmtree(ck_dir)
    if primary and out.is_dir():  # temporary files of a run killed mid-write
        for f in OUTPUTS:
            for tmp in out.glob(f".{f}.*.tmp"):
                tmp.unlink(missing_ok=True)
    if primary:
        _io.write_json(meta_path, meta)
    return done


_DRAW_KEYS = ("param", "latency", "p0_offset", "att0_offset")


def _chunk_results(outputs: list, i: int, c: int, n: int, env: int) -> dict[str, np.ndarray]:
    """Chunk i's per-controller outputs on the host, flattened ("draw.param.mass",
    "c0.rmse_m", ...), the padding draws dropped and the error series kept for the first
    `env` draws of the study only."""
    flat: dict[str, np.ndarray] = {}
    for j, out_j in enumerate(outputs):
        r = _to_host(out_j)
        if j == 0:
            _flatten("draw.", {k: r[k] for k in _DRAW_KEYS}, flat)
        _flatten(f"c{j}.", {k: v for k, v in r.items() if k not in _DRAW_KEYS}, flat)
    keep = min(c, n - i * c)
    flat = {k: v[:keep] for k, v in flat.items()}
    for k in [k for k in flat if k.endswith(".error_series")]:
        flat[k] = flat[k][:max(0, min(keep, env - i * c))]
    return flat


def run_study(study: Study | dict, out: str | os.PathLike | None = None, progress: bool = False,
              resume: bool = False, *, chunk: int | None = None) -> dict:
    """Run a study; returns the summary (as `DIR/summary.json`).

    Args:
      study: a `Study` or a dict of config keys (validated here).
      out: output folder (None: nothing written; the summary only).
      progress: show a tqdm progress bar over chunks.
      resume: reuse the checkpointed chunks in `out` of an interrupted run (killed, Ctrl-C) of
        the same study; the outputs are then the bytes of an uninterrupted run's.
      chunk: override the study's chunk size (the same rule as the config key).

    With `out`, writes summary.json, draws.npz, ecdf_rmse.png, error_envelope.png and
    rmse_vs_params.png, all atomically; completed chunks are checkpointed in out/.checkpoint/
    (removed when the study completes).
    """
    study = from_dict(study) if not isinstance(study, Study) else study
    top = study[""]
    n = top["draws"]
    plan = _plan(study, chunk)
    sharding, c, n_chunks, env_chunks = plan.sharding, plan.c, plan.n_chunks, plan.env_chunks
    nums, gains = plan.nums, plan.gains
    primary = jax.process_index() == 0
    ck_dir = Path(out) / ".checkpoint" if out is not None else None
    if out is not None:
        if Path(out).exists() and not Path(out).is_dir():
            raise JaxquadError(f"--out {shown(out)} exists and is not a folder")
    done: dict[int, dict] = {}
    if out is not None:
        # Same chunk size, device count and compiler (jaxlib, XLA settings: they change the
        # float rounding): the same compiled program, bit-identical results.
        meta = {"fingerprint": study.fingerprint(), "chunk": c, "draws": n,
                "devices": plan.ndev, "jaxlib": jaxlib.__version__, "xla_flags": os.environ.get("XLA_FLAGS", "")}
        done = _reusable_chunks(Path(out), meta, n_chunks, resume, primary)

    env = top["envelope_draws"]
    todo = [i for i in range(n_chunks) if i not in done]
    from jaxquad.io.progress import compiling

    with compiling(f"the study's programs ({len(study.controllers)} controllers)",
                   quiet=not progress):
        programs = _compile(study, plan, sorted({i < env_chunks for i in todo}))

    def dispatch(i):  # asynchronous: returns device arrays still being computed
        idx = _indices(i * c, c, sharding)
        return [programs[(j, i < env_chunks)](nums, gains[j], idx)
                for j in range(len(study.controllers))]

    from jaxquad.io.progress import progress_bar as tqdm

    bar = tqdm(total=n_chunks, initial=len(done), unit="chunk", disable=not progress,
               desc=f"montecarlo {n} draws")
    results: dict[int, dict] = dict(done)
    # One chunk in flight ahead: chunk i + 1 is dispatched before chunk i is fetched, so its
    # computation overlaps chunk i's transfer, checkpoint write and bookkeeping.
    pending = dispatch(todo[0]) if todo else None
    try:
        for pos, i in enumerate(todo):
            current = pending
            pending = dispatch(todo[pos + 1]) if pos + 1 < len(todo) else None
            results[i] = _chunk_results(current, i, c, n, env)
            if ck_dir is not None and primary:
                _write_npz_sorted(ck_dir / f"chunk_{i:06d}.npz", results[i])
            bar.update(1)
    finally:
        bar.close()

    merged = {k: np.concatenate([results[i][k] for i in range(n_chunks) if k in results[i]])
              for k in results[0]}
    summary = _summarize(study, merged, plan.asked, c)
    if out is not None and primary:
        _write_outputs(study, merged, summary, _t_series(study), Path(out))
        shutil.rmtree(ck_dir, ignore_errors=True)
    return summary


def _stats(x: np.ndarray) -> dict:
    if x.size == 0:
        return {"mean": None, "p50": None, "p95": None, "p99": None}
    p = np.percentile(x.astype(np.float64), [50, 95, 99])
    return {"mean": float(np.mean(x.astype(np.float64))), "p50": float(p[0]),
            "p95": float(p[1]), "p99": float(p[2])}


def _summarize(study: Study, merged: dict, chunk: int, chunk_run: int) -> dict:
    top = study[""]
    n = top["draws"]
    out: dict[str, Any] = {
        "draws": n, "scenario": top["scenario"], "wind": top["wind"],
        "duration_s": top["duration"], "seed": top["seed"], "integrator": top["integrator"],
        **vehicles.vehicle_provenance(top["vehicle"], vehicles.load_vehicle(top["vehicle"])),
        # the RMSE and max error count after this (the preset's, capped at half of a
        # shortened flight)
        "transient_s": float(_scenario(study).transient),
        "controllers": {},
    }
    for j, spec in enumerate(study.controllers):
        failed = merged[f"c{j}.failed"].astype(bool)
        ok = ~failed & np.isfinite(merged[f"c{j}.rmse_m"])
        fidx = np.flatnonzero(~ok)
        gains = _gains(study, spec)
        out["controllers"][spec.label] = {
            "controller": spec.name, "gains": spec.gains_path,
            "gain_values": gains_record(gains),
            "rmse_m": _stats(merged[f"c{j}.rmse_m"][ok]),
            "max_error_m": _stats(merged[f"c{j}.max_error_m"][ok]),
            "success_rate": float(ok.sum() / n),
            "failures": {"count": int(fidx.size), "indices": [int(i) for i in fidx]},
        }
    out["study"] = dict(study.as_dict(), chunk=chunk)  # the chunk asked for (an override too)
    out["chunk_run"] = chunk_run  # draws per compiled chunk as run (a multiple of the devices)
    out["environment"] = environment()
    return out


def _write_outputs(study, merged, summary, t_series, out: Path) -> None:
    """draws.npz, the three figures and summary.json in `out`, each atomically."""
    # jaxquad.io.plots first: headless by default, but never over the backend Jupyter chose
    # (matplotlib.use("Agg") here would hide every later figure of a notebook that ran a study)
    from jaxquad.io.plots import style
    import matplotlib.pyplot as plt

    style()
    labels = [s.label for s in study.controllers]
    arrays = {}
    for k, v in merged.items():
        if k.startswith("draw."):
            arrays[k[len("draw."):].replace("param.", "param_")] = v
        else:
            j, rest = k.split(".", 1)
            arrays[f"{labels[int(j[1:])]}/{rest}"] = v
    arrays["index"] = np.arange(study.draws)
    arrays["envelope_t_s"] = t_series
    _write_npz_sorted(out / "draws.npz", arrays)
    for figure, name, dpi in ((_ecdf_figure, "ecdf_rmse.png", 110),
                              (_envelope_figure, "error_envelope.png", 110),
                              (_params_figure, "rmse_vs_params.png", 100)):
        fig = figure(study, merged, summary, t_series)
        _io.save_figure(fig, out / name, dpi=dpi)
        plt.close(fig)
    _io.write_json(out / "summary.json", summary)


def _ecdf_figure(study, merged, summary, t_series):
    """ecdf_rmse.png: the empirical CDF of each controller's RMSE over all draws (failed draws
    count in the denominator, so a curve with failures never reaches 1)."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for j, lab in enumerate(s.label for s in study.controllers):
        ok = ~merged[f"c{j}.failed"].astype(bool)
        x = np.sort(merged[f"c{j}.rmse_m"][ok]) * 100
        if x.size:
            ax.step(x, np.arange(1, x.size + 1) / study.draws, where="post",
                    label=f"{lab} ({ok.sum()} ok)")
    ax.set_xlabel(f"position RMSE after {summary['transient_s']:g} s (cm)")
    ax.set_ylabel("fraction of draws")
    ax.set_title(f"ECDF of RMSE, {study.draws} draws (failures never reach 1)")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    return fig


def _envelope_figure(study, merged, summary, t_series):
    """error_envelope.png: the median and 5-95 % band of |p - p_d| over time of the first
    envelope_draws draws, per controller (failed draws left out)."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for j, lab in enumerate(s.label for s in study.controllers):
        e = merged.get(f"c{j}.error_series")
        if e is None or len(e) == 0:
            continue
        ok = ~merged[f"c{j}.failed"][:len(e)].astype(bool)
        e = e[ok]
        if len(e) == 0:
            continue
        lo, med, hi = np.percentile(e, [5, 50, 95], axis=0)
        line, = ax.plot(t_series, med * 100, label=f"{lab} median ({len(e)} draws)")
        ax.fill_between(t_series, lo * 100, hi * 100, alpha=0.25, color=line.get_color(),
                        label=f"{lab} p5-p95")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("|p - p_d| (cm)")
    ax.set_title("tracking-error envelope (failed draws left out)")
    ax.grid(True, alpha=0.3)
    if ax.has_data():
        ax.legend()
    fig.tight_layout()
    return fig


def _params_figure(study, merged, summary, t_series):
    """rmse_vs_params.png: each draw's RMSE against each drawn quantity that varies (the
    parameter factors, the latency, the initial offset), at most ~5000 draws shown."""
    import matplotlib.pyplot as plt

    labels = [s.label for s in study.controllers]
    cols = []
    for name in UNCERTAIN:
        a = merged[f"draw.param.{name}"]
        if a.ndim == 2:
            cols += [(f"{name} {ax_} factor (-)", a[:, i]) for i, ax_ in enumerate("xyz")]
        else:
            cols.append((f"{name} factor (-)", a))
    cols.append(("latency (control steps)", merged["draw.latency"]))
    cols.append(("|initial offset| (m)", np.linalg.norm(merged["draw.p0_offset"], axis=1)))
    cols = [(lab_, v) for lab_, v in cols if np.ptp(v) > 0] or cols[:1]
    ncol = min(3, len(cols))
    nrow = -(-len(cols) // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4 * ncol, 3 * nrow), squeeze=False)
    sub = slice(None) if study.draws <= 5000 else slice(None, None, study.draws // 5000)
    for a_, (lab_, v) in zip(axes.flat, cols):
        for j, lab in enumerate(labels):
            ok = ~merged[f"c{j}.failed"].astype(bool)
            a_.scatter(v[sub][ok[sub]], merged[f"c{j}.rmse_m"][sub][ok[sub]] * 100, s=3,
                       alpha=0.4, label=lab)
        a_.set_xlabel(lab_)
        a_.set_ylabel("RMSE (cm)")
        a_.grid(True, alpha=0.3)
        if lab_.startswith("latency"):  # whole control steps
            a_.xaxis.set_major_locator(plt.MaxNLocator(integer=True))
    for a_ in list(axes.flat)[len(cols):]:
        a_.axis("off")
    axes.flat[0].legend(markerscale=3)
    fig.suptitle(f"RMSE after {summary['transient_s']:g} s against each drawn parameter "
                 "(failed draws left out)")
    fig.tight_layout()
    return fig
