"""Vehicles by name or file: the presets, vehicle TOML files and tables, and their writer.

A vehicle is a `VehicleParams` (`jaxquad.model.params`).  `load_vehicle` resolves what a user
gives for one (docs/vehicles.md):

- a preset name: "ardrone2" (the paper's Parrot AR.Drone 2.0, the default) or "crazyflie2"
  (the Bitcraze Crazyflie 2.x);
- a path to a TOML file holding `VehicleParams` fields (SI units), optionally `preset = NAME`:
  the fields it gives override that preset's (default "ardrone2");
- a dict of the same keys (the inline `[vehicle]` table of a `tune` or `montecarlo` config);
- a `VehicleParams` (checked and returned).

Every mistake (an unknown key, a wrong type, a NaN, an infinity, a negative value, a matrix that
is not symmetric positive definite) raises `JaxquadError` in one line naming the key.
`vehicle_to_toml` writes a file that `load_vehicle` reads back to the same values exactly.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Callable

import numpy as np

from jaxquad.errors import JaxquadError, shown
from jaxquad.math.pytree import concrete_array
from jaxquad.model.params import VehicleParams, ardrone2, check_params

__all__ = ["PRESETS", "DEFAULT", "FIELDS", "crazyflie2", "load_vehicle", "resolve_vehicle",
           "check_vehicle_spec", "vehicle_to_toml", "vehicle_record", "vehicle_provenance",
           "VEHICLE_HELP"]

DEFAULT = "ardrone2"

# Per field: (unit, what it is). The order is the writer's; every `VehicleParams` field.
FIELDS: dict[str, tuple[str, str]] = {
    "mass": ("kg", "m, > 0"),
    "inertia": ("kg m^2", "J, body FRD: 3 numbers (the diagonal Jxx, Jyy, Jzz) or a 3x3 "
                "symmetric positive definite matrix"),
    "arm": ("m", "centre of mass -> rotor axis (X layout), > 0"),
    "thrust_coeff": ("N/(rad/s)^2", "k_T: rotor thrust f = k_T w^2, > 0"),
    "torque_coeff": ("N m/(rad/s)^2", "k_Q: rotor reaction torque Q = k_Q w^2, > 0"),
    "f_min": ("N", "least thrust per rotor, >= 0"),
    "f_max": ("N", "largest thrust per rotor, > f_min"),
    "motor_tau": ("s", "first-order motor time constant, >= 0 (0: ideal motors)"),
    "rotor_inertia": ("kg m^2", "I_r, one rotor (gyroscopic moment), >= 0"),
    "drag_area": ("m^2", "C_D A, isotropic drag 0.5 rho C_D A |v| v, >= 0"),
    "side_area": ("m^2/rad", "C_Y A, side force per rad of sideslip"),
    "lift_area": ("m^2/rad", "C_L A, lift per rad of angle of attack"),
    "aero_moment": ("m^3", "C A l, the moments (L, M, N) per rad and dynamic pressure: 3 "
                    "numbers"),
    "air_density": ("kg/m^3", "rho, > 0"),
    "gravity": ("m/s^2", "g, along +e3 (NED), > 0"),
    "tilt_max": ("rad", "largest tilt of the commanded thrust axis, in (0, pi/2)"),
}


def crazyflie2(**overrides: Any) -> VehicleParams:
    """The Bitcraze Crazyflie 2.x (stock motors and propellers); any field can be overridden.

    Sources (docs/vehicles.md has the table and the mapping onto jaxquad's conventions):
    J = diag(1.657171e-5, 1.6655602e-5, 2.9261652e-5) kg m^2, k_T = 1.28192e-8 N/(rad/s)^2 and
    the torque-to-thrust ratio 0.005964552 m (k_Q = k_T * 0.005964552), the linear drag
    9.1785e-7 kg/rad per unit of summed rotor speed (J. Förster, System Identification of the
    Crazyflie 2.0 Nano Quadrocopter, ETH Zurich BSc thesis, 2015); m = 0.027 kg (Bitcraze's
    take-off weight, as gym-pybullet-drones' cf2x); arm 0.046 m (B. Landry, MIT thesis,
    2015); f_max = 0.12 N per rotor, the rotor's first-order response and the propeller inertia
    (utiasDSL drone-models, cf2x_L250); tilt limit 20 deg (crazyflie-firmware's position
    controller).
    """
    values = dict(_CRAZYFLIE2)
    # fresh arrays per vehicle, as VehicleParams' own defaults
    values["inertia"] = np.diag(values["inertia"])
    values["aero_moment"] = np.array(values["aero_moment"], np.float64)
    unknown = set(overrides) - set(FIELDS)
    if unknown:
        raise JaxquadError(f"unknown vehicle parameter(s): {', '.join(sorted(unknown))}")
    values.update(overrides)
    return VehicleParams(**values)


_CRAZYFLIE2: dict[str, Any] = {
    "mass": 0.027,
    "inertia": [1.657171e-5, 1.6655602e-5, 2.9261652e-5],  # Förster's principal values
    "arm": 0.046,
    "thrust_coeff": 1.28192e-8,
    "torque_coeff": 7.6461e-11,   # 1.28192e-8 * 0.005964552 (c_tf ~ 5.965 mm)
    "f_min": 0.0,
    "f_max": 0.12,
    # drone-models' spin-up rate 7.3556 + 2 * 2.4444e-4 * w_hover (rpm/s per rpm), linearised
    # at hover: ~16.6 1/s
    "motor_tau": 0.06,
    "rotor_inertia": 3.452e-8,
    # Förster's linear drag 9.1785e-7 * sum(w) at hover, k_v = 8.34e-3 kg/s, equated with the
    # quadratic law at 1 m/s: C_D A = 2 k_v / (rho * 1 m/s)
    "drag_area": 0.0136,
    "side_area": 0.0,
    "lift_area": 0.0,
    "aero_moment": [0.0, 0.0, 0.0],
    "air_density": 1.225,
    "gravity": 9.80665,
    "tilt_max": 0.3490658503988659,  # 20 deg
}

PRESETS: dict[str, Callable[..., VehicleParams]] = {"ardrone2": ardrone2,
                                                    "crazyflie2": crazyflie2}


# --- reading -----------------------------------------------------------------------------------


def _number(rule: str) -> Callable[[str, Any], float]:
    """A scalar field's check: a finite number (int or float, not a bool) meeting `rule`."""
    from jaxquad.io.schema import check_number

    def check(name: str, value: Any) -> float:
        v = check_number(name, value)
        ok = {"> 0": v > 0, ">= 0": v >= 0, "": True,
              "in (0, pi/2)": 0 < v < math.pi / 2}[rule]
        if not ok:
            raise JaxquadError(f"config key {name} must be {rule} (got {value!r})")
        return v

    return check


def _numbers(name: str, value: Any, n: int) -> list[float]:
    from jaxquad.io.schema import check_number

    if not isinstance(value, list) or len(value) != n:
        raise JaxquadError(f"config key {name} must be a list of {n} numbers (got {value!r})")
    return [check_number(f"{name}[{i}]", x) for i, x in enumerate(value)]


def _inertia(name: str, value: Any) -> np.ndarray:
    """3 numbers (the diagonal, each > 0) or 3 rows of 3 numbers, as a (3, 3) float64 array
    (symmetry and positive definiteness are `VehicleParams`' checks)."""
    if isinstance(value, list) and len(value) == 3 and all(isinstance(r, list) for r in value):
        return np.array([_numbers(f"{name}[{i}]", r, 3) for i, r in enumerate(value)])
    if isinstance(value, list) and len(value) == 3:
        d = _numbers(name, value, 3)
        for i, x in enumerate(d):
            if not x > 0:
                raise JaxquadError(f"config key {name}[{i}] must be > 0 (got {x!r})")
        return np.diag(d)
    raise JaxquadError(f"config key {name} must be 3 numbers (the diagonal) or a 3x3 matrix "
                       f"(3 lists of 3 numbers) (got {value!r})")


def _preset(name: str, value: Any) -> str:
    if not isinstance(value, str) or value not in PRESETS:
        raise JaxquadError(f"config key {name} must be one of {', '.join(PRESETS)} "
                           f"(got {value!r})")
    return value


_RULES = {"mass": "> 0", "arm": "> 0", "thrust_coeff": "> 0", "torque_coeff": "> 0",
          "f_min": ">= 0", "f_max": "> 0", "motor_tau": ">= 0", "rotor_inertia": ">= 0",
          "drag_area": ">= 0", "side_area": "", "lift_area": "", "air_density": "> 0",
          "gravity": "> 0", "tilt_max": "in (0, pi/2)"}


def _schema(section: str) -> dict:
    """The `jaxquad.io.schema` schema of a vehicle table, its keys in `section` ("" for a
    file's top level, "vehicle" for a config's table); every default None (not given)."""
    from jaxquad.io.schema import ANY, Key

    keys = {"preset": Key(str, None, ANY, "the preset the other keys override",
                          check=_preset)}
    for f, (unit, what) in FIELDS.items():
        if f == "inertia":
            check = _inertia
        elif f == "aero_moment":
            def check(name, value):
                return np.array(_numbers(name, value, 3))
        else:
            check = _number(_RULES[f])
        keys[f] = Key(float, None, ANY, f"{what}, {unit}", check=check)
    return {"": {}, section: keys} if section else {"": keys}


def _from_table(table: Any, section: str, where: str) -> VehicleParams:
    """The `VehicleParams` of a vehicle table: its preset (default "ardrone2") with the given
    fields; `section` names the keys in messages, `where` prefixes the constructor's."""
    from jaxquad.io.schema import validate

    if section:
        if not isinstance(table, dict):
            raise JaxquadError(f"config key {section} must be a preset name, a vehicle file "
                               f"or a table [{section}] (got {table!r})")
        got = validate({section: table}, _schema(section))[section]
    else:
        got = validate(table, _schema(""))[""]
    preset = got.pop("preset") or DEFAULT
    given = {k: v for k, v in got.items() if v is not None}
    try:
        return PRESETS[preset](**given)
    except JaxquadError as e:  # a rule between fields (f_max > f_min, J positive definite)
        raise JaxquadError(f"{where}: {e}") from None


def _looks_like_path(s: str) -> bool:
    return s.endswith(".toml") or os.sep in s or "/" in s


def _exists(p: Path) -> bool:
    """Whether `p` exists; a name no file can have (a NUL, too long) does not."""
    try:
        return p.exists()
    except (OSError, ValueError):
        return False


def _find(path: str | os.PathLike, base_dir: str | os.PathLike | None) -> Path:
    """A vehicle file's path: as given, else (relative, not found) under `base_dir`."""
    p = Path(path)
    if not p.is_absolute() and not _exists(p) and base_dir is not None:
        q = Path(base_dir) / p
        if _exists(q):
            return q
    return p


def resolve_vehicle(spec: Any = None, base_dir: str | os.PathLike | None = None
                    ) -> tuple[VehicleParams, Any]:
    """The vehicle `spec` names, and how it was named as resolved.

    Args:
      spec: None (the default preset), a preset name, a TOML file path (str or path-like), a
        dict (a vehicle table), or a `VehicleParams`.
      base_dir: where a relative file path is looked for when it is not found relative to the
        working folder (a config file's folder).

    Returns:
      (params, source): source is the preset name, the file's absolute path (str), the dict
      as given, or "params" for a `VehicleParams`.

    Raises:
      JaxquadError: an unknown preset, a missing or unreadable file, or a bad key or value;
        one line naming it.
    """
    if spec is None:
        return PRESETS[DEFAULT](), DEFAULT
    if isinstance(spec, VehicleParams):
        check_params(spec)
        return spec, "params"
    if isinstance(spec, dict):
        return _from_table(spec, "vehicle", "config section [vehicle]"), spec
    if isinstance(spec, (str, os.PathLike)):
        s = os.fspath(spec)
        if isinstance(spec, str) and s in PRESETS:
            return PRESETS[s](), s
        p = _find(s, base_dir) if s else None
        found = p is not None and _exists(p)
        if not found and not (isinstance(spec, os.PathLike) or _looks_like_path(s)):
            quoted = repr(s[:60]) + ("..." if len(s) > 60 else "")
            raise JaxquadError(f"unknown vehicle {quoted}: a preset ({', '.join(PRESETS)}) or a "
                               "vehicle file (.toml)")
        if not found:
            raise JaxquadError(f"vehicle file not found: {shown(s)}")
        from jaxquad.io.schema import read_toml

        try:
            doc = read_toml(p)
            # a file may hold its fields at the top level or in one [vehicle] table
            if set(doc) == {"vehicle"} and isinstance(doc["vehicle"], dict):
                doc = doc["vehicle"]
            params = _from_table(doc, "", f"vehicle file {shown(s)}")
        except JaxquadError as e:
            msg = str(e)
            raise JaxquadError(msg if msg.startswith("vehicle file") else
                               f"vehicle file {shown(s)}: {msg}") from None
        return params, str(p.resolve())
    raise JaxquadError(f"a vehicle is a preset name, a .toml file, a table or a VehicleParams "
                       f"(got {type(spec).__name__})")


def load_vehicle(spec: Any = None, base_dir: str | os.PathLike | None = None) -> VehicleParams:
    """A vehicle's `VehicleParams` from a preset name, a TOML file, a table or itself.

    Args:
      spec: "ardrone2" | "crazyflie2", a path to a vehicle TOML file (docs/vehicles.md: every
        `VehicleParams` field in SI units, `preset = NAME` for the fields not given), a dict of
        the same keys, a `VehicleParams`, or None (the default, "ardrone2").
      base_dir: as in `resolve_vehicle`.

    Returns:
      The `VehicleParams` (Python floats and float64 NumPy arrays, as the presets give;
      `.astype(dtype)` for JAX arrays).

    Raises:
      JaxquadError: as `resolve_vehicle`.

    Example:
      >>> from jaxquad.simulation.rollout import simulate
      >>> res = simulate("circle", params=load_vehicle("crazyflie2"))  # doctest: +SKIP
    """
    return resolve_vehicle(spec, base_dir)[0]


def check_vehicle_spec(name: str, value: Any) -> Any:
    """A config's `vehicle` key checked (a `jaxquad.io.schema.Key` check): a preset name or a
    file path (str, checked when the config's loader resolves it against the config's folder)
    or a table (its keys and values checked now).  Returns the value as given (None: the
    default)."""
    if value is None or isinstance(value, str):
        return value
    if isinstance(value, dict):
        _from_table(value, name, f"config section [{name}]")
        return value
    raise JaxquadError(f"config key {name} must be a preset name ({', '.join(PRESETS)}), a "
                       f"vehicle file or a table [{name}] (got {value!r})")


# --- writing -----------------------------------------------------------------------------------


def _values(params: VehicleParams) -> dict[str, np.ndarray]:
    """Every field of one vehicle as a float64 array; per-run (batched) or traced parameters
    are refused."""
    check_params(params)
    out = {}
    for f in FIELDS:
        a = concrete_array(getattr(params, f))
        if a is None:
            raise JaxquadError(f"vehicle parameter {f} is traced: only concrete parameters can "
                               "be written")
        want = {"inertia": (3, 3), "aero_moment": (3,)}.get(f, ())
        if a.shape != want:
            raise JaxquadError(f"vehicle parameter {f} has shape {a.shape}; one vehicle's is "
                               f"{want} (per-run parameters are written one vehicle at a time)")
        out[f] = a
    return out


def _toml_value(a: np.ndarray, diagonal_ok: bool = False) -> str:
    # repr of a float is its shortest round-trip form, which TOML reads back to the same double
    if a.ndim == 0:
        return repr(float(a))
    if diagonal_ok and not np.any(a[~np.eye(3, dtype=bool)]):
        a = np.diag(a)
    if a.ndim == 1:
        return "[" + ", ".join(repr(float(x)) for x in a) + "]"
    return "[" + ", ".join(_toml_value(r) for r in a) + "]"


def vehicle_to_toml(params: VehicleParams, preset: str | None = None) -> str:
    """A vehicle TOML file (every field, with its unit) that `load_vehicle` reads back to the
    same values exactly (a float32 leaf to its float32 value).

    Args:
      params: one vehicle's concrete `VehicleParams` (no batch axis).
      preset: written as a comment only (what the vehicle was derived from).

    Returns:
      The file's text: one `key = value  # unit: meaning` line per field; the inertia as its
      diagonal when the products of inertia are zero, else as a 3x3 matrix.
    """
    vals = _values(params)
    lines = ["# jaxquad vehicle file (docs/vehicles.md): VehicleParams fields, SI units, body "
             "frame FRD."]
    if preset is not None:
        lines.append(f"# derived from the {preset} preset")
    for f, (unit, what) in FIELDS.items():
        lines.append(f"{f} = {_toml_value(vals[f], diagonal_ok=f == 'inertia')}  "
                     f"# {unit}: {what}")
    return "\n".join(lines) + "\n"


def vehicle_record(params: VehicleParams) -> dict[str, Any]:
    """One vehicle's fields as a JSON object {field: number or nested list} (what a results
    file records of a vehicle that is not the default)."""
    return {f: (float(a) if a.ndim == 0 else a.tolist()) for f, a in _values(params).items()}



def vehicle_provenance(source: Any, params: VehicleParams) -> dict[str, Any]:
    """What a results file records of the vehicle flown: "vehicle", the preset name or the
    file's path as resolved ("table" for a config's [vehicle] table, "params" for a
    `VehicleParams` given in Python), and unless it is the default preset "vehicle_params",
    every field (`vehicle_record`).

    Args:
      source: `resolve_vehicle`'s second value.
      params: the vehicle.
    """
    name = source if isinstance(source, str) else "table"
    if name == DEFAULT:
        return {"vehicle": name}
    return {"vehicle": name, "vehicle_params": vehicle_record(params)}


# the command line's --vehicle (simulate, compare, tune, montecarlo, figures)
VEHICLE_HELP = (f"the vehicle: a preset ({', '.join(PRESETS)}) or a vehicle TOML file "
                "(docs/vehicles.md)")
