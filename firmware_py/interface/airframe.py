"""Airframe description: load, validate and expose the vehicle's physical parameters.

An airframe file is TOML. Every entry is an inline table ``{ value = ..., source = "..." }``;
the unit is part of the key name. The schema below is the single declaration of every
field: its section, range and meaning. :func:`load_airframe` rejects unknown keys,
missing keys, non-numeric or non-finite values and values out of range, naming the
offending entry. A few keys are optional (:data:`OPTIONAL_DEFAULTS`): ``servos.slew_m_s``
absent or 0 means a plain first-order servo without a slew limit (the paper's model).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

__all__ = ["Airframe", "AirframeError", "AIRFRAME_SCHEMA", "OPTIONAL_DEFAULTS", "load_airframe", "reference_airframe"]


class AirframeError(ValueError):
    """An airframe file or value is malformed, incomplete or out of range."""


@dataclass(frozen=True)
class _Field:
    section: str
    key: str
    attr: str
    low: float
    high: float
    description: str


#: Every airframe field, declared once: (section, key, attribute, low, high, meaning).
AIRFRAME_SCHEMA: tuple[_Field, ...] = tuple(
    _Field(*row)
    for row in (
        ("mass", "body_kg", "body_mass_kg", 0.05, 100.0, "body mass without the moving masses"),
        ("mass", "moving_mass_kg", "moving_mass_kg", 1e-4, 10.0, "mass of each of the four moving masses"),
        ("mass", "body_inertia_xx_kg_m2", "body_inertia_xx_kg_m2", 1e-6, 100.0, "body inertia about its CoG, x"),
        ("mass", "body_inertia_yy_kg_m2", "body_inertia_yy_kg_m2", 1e-6, 100.0, "body inertia about its CoG, y"),
        ("mass", "body_inertia_zz_kg_m2", "body_inertia_zz_kg_m2", 1e-6, 100.0, "body inertia about its CoG, z"),
        ("mass", "moving_mass_inertia_kg_m2", "moving_mass_inertia_kg_m2", 0.0, 1.0, "each moving mass about its CoG"),
        ("mass", "body_cog_z_m", "body_cog_z_m", -1.0, 1.0, "body CoG below the frame centre (FRD z)"),
        ("mass", "mass_plane_z_m", "mass_plane_z_m", -1.0, 1.0, "moving-mass plane below the frame centre"),
        ("geometry", "frame_side_m", "frame_side_m", 0.02, 10.0, "side l of the square frame"),
        ("geometry", "mass_travel_m", "mass_travel_m", 1e-3, 5.0, "largest displacement of a mass from centre"),
        ("geometry", "gear_height_m", "gear_height_m", 0.0, 2.0, "landing feet below the frame centre"),
        ("geometry", "imu_x_m", "imu_x_m", -1.0, 1.0, "IMU position from the frame centre, x (FRD)"),
        ("geometry", "imu_y_m", "imu_y_m", -1.0, 1.0, "IMU position, y (FRD)"),
        ("geometry", "imu_z_m", "imu_z_m", -1.0, 1.0, "IMU position, z (FRD)"),
        ("rotors", "thrust_coeff_n_s2", "thrust_coeff_n_s2", 1e-9, 1.0, "thrust b per rotor, N/(rad/s)^2"),
        ("rotors", "drag_torque_coeff_n_m_s2", "drag_torque_coeff_n_m_s2", 0.0, 1.0, "reaction torque d, N m/(rad/s)^2"),
        ("rotors", "speed_max_rad_s", "rotor_speed_max_rad_s", 1.0, 1e5, "largest rotor speed"),
        ("rotors", "speed_min_rad_s", "rotor_speed_min_rad_s", 0.0, 1e5, "smallest rotor speed"),
        ("rotors", "time_constant_s", "rotor_time_constant_s", 1e-4, 5.0, "first-order rotor time constant"),
        ("rotors", "inertia_kg_m2", "rotor_inertia_kg_m2", 0.0, 1.0, "rotor inertia about its spin axis"),
        ("rotors", "tilt_deg", "rotor_tilt_deg", -45.0, 45.0, "thrust axis tilt about body x (Table 1 Cond 3)"),
        ("rotors", "efficiency", "rotor_efficiency", 0.05, 2.0, "thrust and torque scale (Table 1 Cond 4)"),
        ("servos", "time_constant_s", "servo_time_constant_s", 1e-4, 5.0, "first-order mass-servo time constant"),
        ("servos", "slew_m_s", "servo_slew_m_s", 0.0, 100.0, "largest mass speed (0: no slew limit)"),
        ("aero", "drag_x_n_s2_m2", "drag_x_n_s2_m2", 0.0, 100.0, "quadratic body drag, x"),
        ("aero", "drag_y_n_s2_m2", "drag_y_n_s2_m2", 0.0, 100.0, "quadratic body drag, y"),
        ("aero", "drag_z_n_s2_m2", "drag_z_n_s2_m2", 0.0, 100.0, "quadratic body drag, z"),
        ("environment", "gravity_m_s2", "gravity_m_s2", 0.0, 100.0, "gravitational acceleration"),
    )
)


#: Attributes whose key may be left out of a file, and the value they then take.
OPTIONAL_DEFAULTS: dict[str, float] = {"servo_slew_m_s": 0.0}


@dataclass(frozen=True)
class Airframe:
    """Physical parameters of one moving-mass bi-rotor (SI units, FRD body frame).

    Build one with :func:`load_airframe` or :func:`reference_airframe`; derive variants
    with :func:`dataclasses.replace` (values are re-validated).
    """

    name: str
    body_mass_kg: float
    moving_mass_kg: float
    body_inertia_xx_kg_m2: float
    body_inertia_yy_kg_m2: float
    body_inertia_zz_kg_m2: float
    moving_mass_inertia_kg_m2: float
    body_cog_z_m: float
    mass_plane_z_m: float
    frame_side_m: float
    mass_travel_m: float
    gear_height_m: float
    imu_x_m: float
    imu_y_m: float
    imu_z_m: float
    thrust_coeff_n_s2: float
    drag_torque_coeff_n_m_s2: float
    rotor_speed_max_rad_s: float
    rotor_speed_min_rad_s: float
    rotor_time_constant_s: float
    rotor_inertia_kg_m2: float
    rotor_tilt_deg: float
    rotor_efficiency: float
    servo_time_constant_s: float
    servo_slew_m_s: float
    drag_x_n_s2_m2: float
    drag_y_n_s2_m2: float
    drag_z_n_s2_m2: float
    gravity_m_s2: float
    sources: tuple[tuple[str, str], ...] = ()

    def __post_init__(self) -> None:
        for field in AIRFRAME_SCHEMA:
            value = getattr(self, field.attr)
            _check_value(f"{field.section}.{field.key}", value, field.low, field.high)
            object.__setattr__(self, field.attr, float(value))
        if self.rotor_speed_min_rad_s >= self.rotor_speed_max_rad_s:
            raise AirframeError("rotors.speed_min_rad_s must be below rotors.speed_max_rad_s")
        if self.mass_travel_m > self.frame_side_m / 2 + 1e-12:
            raise AirframeError("geometry.mass_travel_m cannot exceed half the frame side (the masses ride on it)")

    @property
    def total_mass_kg(self) -> float:
        """Total mass M = M_b + 4 m."""
        return self.body_mass_kg + 4.0 * self.moving_mass_kg

    @property
    def mass_ratio(self) -> float:
        """mu = m / M, the CoG shift per unit mass displacement is 2 mu."""
        return self.moving_mass_kg / self.total_mass_kg

    @property
    def hover_rotor_speed_rad_s(self) -> float:
        """Rotor speed at which two rotors carry the weight: sqrt(M g / (2 b eta))."""
        return math.sqrt(
            self.total_mass_kg * self.gravity_m_s2 / (2.0 * self.thrust_coeff_n_s2 * self.rotor_efficiency)
        )

    @property
    def max_thrust_n(self) -> float:
        """Total thrust of both rotors at full speed."""
        return 2.0 * self.rotor_efficiency * self.thrust_coeff_n_s2 * self.rotor_speed_max_rad_s**2

    @property
    def imu_position_m(self) -> tuple[float, float, float]:
        """IMU position in the body frame (FRD, from the frame centre)."""
        return (self.imu_x_m, self.imu_y_m, self.imu_z_m)

    def hover_inertia_kg_m2(self) -> tuple[float, float, float]:
        """Diagonal of the inertia about the CoG with the masses centred (paper eq. 24 at chi = Upsilon = 0)."""
        m, l = self.moving_mass_kg, self.frame_side_m
        pz = 4.0 * m * self.mass_plane_z_m**2 + self.body_mass_kg * self.body_cog_z_m**2
        zc = (4.0 * m * self.mass_plane_z_m + self.body_mass_kg * self.body_cog_z_m) / self.total_mass_kg
        pz -= self.total_mass_kg * zc**2
        spread = m * l * l / 2.0
        ixx = self.body_inertia_xx_kg_m2 + 4.0 * self.moving_mass_inertia_kg_m2 + spread + pz
        iyy = self.body_inertia_yy_kg_m2 + 4.0 * self.moving_mass_inertia_kg_m2 + spread + pz
        izz = self.body_inertia_zz_kg_m2 + 4.0 * self.moving_mass_inertia_kg_m2 + 2.0 * spread
        return (ixx, iyy, izz)

    @property
    def servo_slew_limited(self) -> bool:
        """True if the mass servos have a slew limit (``servo_slew_m_s`` > 0)."""
        return self.servo_slew_m_s > 0.0

    def source_of(self, attr: str) -> str:
        """The documented source or assumption behind one field."""
        return dict(self.sources).get(attr, "")


def _check_value(where: str, value: object, low: float, high: float) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise AirframeError(f"{where}: expected a number, got {value!r}")
    if not math.isfinite(value):
        raise AirframeError(f"{where}: value must be finite, got {value!r}")
    if not low <= value <= high:
        raise AirframeError(f"{where}: {value!r} is outside the allowed range [{low:g}, {high:g}]")


def _parse(document: dict, origin: str) -> Airframe:
    name = document.get("name", "unnamed")
    if not isinstance(name, str):
        raise AirframeError(f"{origin}: 'name' must be a string")
    known_sections = {f.section for f in AIRFRAME_SCHEMA}
    for section in document:
        if section != "name" and section not in known_sections:
            raise AirframeError(f"{origin}: unknown section [{section}]")
    values: dict[str, float] = {}
    sources: list[tuple[str, str]] = []
    for section in known_sections:
        table = document.get(section)
        if not isinstance(table, dict):
            raise AirframeError(f"{origin}: missing section [{section}]")
        declared = {f.key for f in AIRFRAME_SCHEMA if f.section == section}
        unknown = sorted(set(table) - declared)
        if unknown:
            raise AirframeError(f"{origin}: unknown key(s) in [{section}]: {', '.join(unknown)}")
    for field in AIRFRAME_SCHEMA:
        where = f"{origin}: {field.section}.{field.key}"
        if field.key not in document[field.section]:
            if field.attr not in OPTIONAL_DEFAULTS:
                raise AirframeError(f"{where} is missing")
            values[field.attr] = OPTIONAL_DEFAULTS[field.attr]
            sources.append((field.attr, "default: absent from the file"))
            continue
        entry = document[field.section][field.key]
        if isinstance(entry, dict):
            if set(entry) - {"value", "source"} or "value" not in entry:
                raise AirframeError(f"{where}: expected {{ value = ..., source = \"...\" }}")
            source = entry.get("source", "")
            if not isinstance(source, str):
                raise AirframeError(f"{where}: source must be a string")
            entry = entry["value"]
        else:
            source = ""
        _check_value(where, entry, field.low, field.high)
        values[field.attr] = float(entry)
        sources.append((field.attr, source))
    return Airframe(name=name, sources=tuple(sources), **values)


def load_airframe(path: str | Path) -> Airframe:
    """Load and validate an airframe file.

    Parameters
    ----------
    path : str or Path
        TOML airframe file.

    Returns
    -------
    Airframe

    Raises
    ------
    AirframeError
        If the file cannot be read or parsed, or any entry is missing, unknown or invalid.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise AirframeError(f"cannot read airframe file {path}: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise AirframeError(f"{path}: not a UTF-8 text file") from exc
    try:
        document = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise AirframeError(f"{path}: not valid TOML: {exc}") from exc
    return _parse(document, str(path))


def reference_airframe() -> Airframe:
    """The authors' airframe (``firmware_py/interface/airframes/reference.toml``)."""
    text = resources.files("firmware_py.interface").joinpath("airframes/reference.toml").read_text(encoding="utf-8")
    return _parse(tomllib.loads(text), "reference.toml")


def replace(airframe: Airframe, **changes: float) -> Airframe:
    """A copy of ``airframe`` with some fields changed (validated like a loaded file)."""
    return dataclasses.replace(airframe, **changes)
