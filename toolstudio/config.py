"""The rig: one frozen dataclass tree, saved into every dataset and checkpoint.

A model trained on one rig predicts nonsense on another (other link lengths, another crop), so the
whole rig travels with the data and is compared on load. All image geometry (metres ↔ pixels) is
derived from these numbers in `toolstudio.geometry`; nothing else hard-codes a crop or a scale.

Frames: metres and radians; x right, y forward from the arm base, counter-clockwise positive;
θ = 0 points both links straight along +y (the paper's initial posture).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from toolstudio import paper
from toolstudio.inputs import echo, parse_toml, read_input_text


class ConfigError(ValueError):
    """A config or layout file that cannot be used as it is; the message says what to change."""


@dataclass(frozen=True)
class ArmConfig:
    """The 2-DOF planar arm (two Dynamixel XM430-W350-R in the paper)."""

    base: tuple[float, float] = (0.0, 0.0)
    link_lengths: tuple[float, ...] = (0.15, 0.10)
    theta_min: tuple[float, ...] = (paper.theta_min, paper.theta_min)
    theta_max: tuple[float, ...] = (paper.theta_max, paper.theta_max)
    link_radius: float = 0.012  # half the width of the physical links (collision + drawing)
    joint_speed: float = 0.5  # rad/s of the joint with the larger change (constant-velocity move)

    @property
    def n_joints(self) -> int:
        return len(self.link_lengths)


@dataclass(frozen=True)
class WorkspaceConfig:
    """The task image: a top-down crop of the table, resized to `image_size`² (≈7.8 mm/px)."""

    x_range: tuple[float, float] = (-0.25, 0.25)
    y_range: tuple[float, float] = (0.0, 0.5)
    image_size: int = paper.image_size


@dataclass(frozen=True)
class ToolConfig:
    """The wire tool, its image frame and the rules a bent wire must obey.

    The tool image is the raster of the wire in the link-2 tip frame (y_t along link 2, x_t to its
    right) over `x_range` × `y_range`, mount at the bottom centre. Mirroring the image left↔right
    mirrors the wire.
    """

    wire_diameter: float = 0.003
    x_range: tuple[float, float] = (-0.15, 0.15)
    y_range: tuple[float, float] = (0.0, 0.30)
    image_size: int = paper.image_size
    random_length: tuple[float, float] = (0.12, 0.25)  # random tools are rescaled into this range
    max_length: float = 0.30
    min_bend_radius: float = 0.004  # inner radius a hand bender or a guide peg can make
    min_straight: float = 0.010  # straight wire between two bends
    max_bend_angle: float = math.radians(135.0)
    mount_radius: float = 0.008  # a wire must start within this distance of the mount


OBJECT_SHAPES = ("circle", "square")  # the object's footprint on the table (`ObjectConfig.shape`)
# A square's mean distance from its centre, per side: (√2 + ln(1 + √2)) / 6. Its Coulomb
# friction torque on the table is μN times this mean lever arm (a disc's is ⅔ of its radius).
SQUARE_MEAN_LEVER = (math.sqrt(2) + math.log(1 + math.sqrt(2))) / 6


@dataclass(frozen=True)
class ObjectConfig:
    """The red object pushed around the table: a cylinder (`circle`) or a square block."""

    diameter: float = 0.04  # of a circle
    mass: float = 0.03
    table_mu: float = 0.4  # Coulomb friction object ↔ table
    contact_mu: float = 0.3  # friction object ↔ arm / wire
    gravity: float = 9.81
    shape: str = "circle"  # one of OBJECT_SHAPES
    side: float = 0.04  # of a square

    @property
    def radius(self) -> float:
        """The radius of the circle that holds the object (a square's half-diagonal): what the
        overlap tests, reach screens and placement margins keep clear, conservatively."""
        return self.side / math.sqrt(2) if self.shape == "square" else self.diameter / 2

    def scaled(self, factor: float) -> ObjectConfig:
        """The object `factor` × its size (a trial's varied object), the rest as it is."""
        if self.shape == "square":
            return dataclasses.replace(self, side=self.side * factor)
        return dataclasses.replace(self, diameter=self.diameter * factor)


@dataclass(frozen=True)
class CameraConfig:
    """The top-down colour camera (D435 colour stream in the paper).

    The simulated camera is an ideal orthographic view of `view_x` × `view_y`; the real one gets a
    homography from calibration. Both feed the same segmentation.
    """

    width: int = 640
    height: int = 480
    view_x: tuple[float, float] = (-0.40, 0.40)
    view_y: tuple[float, float] = (-0.03, 0.57)
    noise_sigma: float = 0.0  # additive Gaussian pixel noise of the simulated camera (0..255)
    # Crops are segmented at `supersample` × the image size before INTER_AREA down-sampling.
    supersample: int = 4
    task_coverage: float = 0.5  # fraction of a 64×64 pixel the object must cover to be white
    tool_coverage: float = 0.15  # a 3 mm wire covers ≈ 0.6 of a 4.7 mm pixel: keep thin wires
    morph_kernel: int = 3  # elliptic kernel (supersampled px) of the closing and the opening


@dataclass(frozen=True)
class SimConfig:
    """The pymunk world; the simulator's docstrings (`toolstudio.rig.sim.world`) say why these numbers."""

    dt: float = 1 / 120  # upper bound of the physics step [s]
    frames_per_move: int = 25  # camera frames of a move (plus the start frame)
    iterations: int = 10
    collision_slop: float = 2e-4
    pinch_speed: float = 1.0  # an object faster than this [m/s] was squeezed out: reported
    max_step_travel: float = 0.002  # no arm or wire point moves more per physics step [m]
    settle_time: float = 1.0  # after a move, at most this long [s] for the object to come to rest


@dataclass(frozen=True)
class RigConfig:
    """Everything about the rig a dataset or a model depends on."""

    arm: ArmConfig = field(default_factory=ArmConfig)
    workspace: WorkspaceConfig = field(default_factory=WorkspaceConfig)
    tool: ToolConfig = field(default_factory=ToolConfig)
    object: ObjectConfig = field(default_factory=ObjectConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    sim: SimConfig = field(default_factory=SimConfig)

    # -- serialisation ---------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """The rig as plain data; a circle's object has no shape or side, so the rigs written
        before there were squares keep their dict, fingerprint and stored comparisons."""
        data = dataclasses.asdict(self)
        if self.object.shape == "circle":
            del data["object"]["shape"], data["object"]["side"]
        return data

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RigConfig:
        return _build(cls, data, "rig")

    @classmethod
    def load(cls, path: str | Path) -> RigConfig:
        """Read a rig from a TOML file (sections [arm], [tool], ...), defaults for what is absent."""
        data = load_toml(path, "rig config")
        return cls.from_dict(data.get("rig", data))

    def fingerprint(self) -> str:
        """Short hash of what a trained model depends on (sim and camera noise excluded)."""
        relevant = {k: v for k, v in self.to_dict().items() if k not in ("sim",)}
        relevant["camera"] = {
            k: v
            for k, v in relevant["camera"].items()
            if k not in ("noise_sigma", "width", "height")
        }
        blob = json.dumps(relevant, sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]

    def differences(self, other: RigConfig) -> list[str]:
        """Human-readable list of the fields in which two rigs differ (for refusal messages)."""
        return _diff(self.to_dict(), other.to_dict(), "")


def _build(cls: type, data: dict[str, Any], where: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a table, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(
            f"{where}: unknown key(s) {', '.join(unknown)}; known keys: {', '.join(sorted(fields))}"
        )
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        f = fields[name]
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        if dataclasses.is_dataclass(default):
            kwargs[name] = _build(type(default), value, f"{where}.{name}")
        elif isinstance(default, tuple):
            per_joint = name in _PER_JOINT  # as many as the arm has joints; ranges are pairs
            if not isinstance(value, list | tuple) or not (
                len(value) >= 1 if per_joint else len(value) == len(default)
            ):
                raise ConfigError(
                    f"{where}.{name}: expected a list of "
                    f"{'one number per joint' if per_joint else f'{len(default)} numbers'} like "
                    f"{list(default)}, got {echo(value)}"
                )
            kwargs[name] = tuple(_number(v, f"{where}.{name}", float) for v in value)
        elif isinstance(default, bool):
            if not isinstance(value, bool):
                raise ConfigError(f"{where}.{name}: expected true or false, got {echo(value)}")
            kwargs[name] = value
        elif isinstance(default, str):
            choices = _CHOICES[name]
            if value not in choices:
                raise ConfigError(
                    f"{where}.{name}: expected one of {', '.join(choices)}, got {echo(value)}"
                )
            kwargs[name] = value
        elif isinstance(default, int):
            kwargs[name] = _number(value, f"{where}.{name}", int)
        else:
            kwargs[name] = _number(value, f"{where}.{name}", float)
    lengths = {len(kwargs[k]) for k in _PER_JOINT if k in kwargs}
    if cls is ArmConfig and len(lengths) > 1:
        raise ConfigError(
            f"{where}: {', '.join(sorted(_PER_JOINT))} must have one entry per joint each"
        )
    for name, value in kwargs.items():
        if not dataclasses.is_dataclass(value):
            _check_physical(name, value, f"{where}.{name}")
    return cls(**kwargs)


_PER_JOINT = frozenset({"link_lengths", "theta_min", "theta_max"})
_CHOICES = {"shape": OBJECT_SHAPES}  # the rig's text values and what each may be
# Values of a rig that may have any sign (positions, angles, the ranges of a frame); every other
# number is a size, a mass, a speed, a count or a coefficient and must be > 0, or ≥ 0 for these.
_SIGNED = frozenset({"base", "theta_min", "theta_max", "x_range", "y_range", "view_x", "view_y"})
_MAY_BE_ZERO = frozenset({"noise_sigma", "collision_slop", "table_mu", "contact_mu", "settle_time"})
_RANGES = frozenset({"x_range", "y_range", "view_x", "view_y", "random_length"})
MAX_MAGNITUDE = 1e6  # no rig value is anywhere near: 1e308 is a typo that overflows geometry


def _check_physical(name: str, value: Any, where: str) -> None:
    """Refuse a rig value no rig can have (a negative link, a zero mass, an empty range), on
    load: a dataset, layout or rig file with one used to be collected from or trained on."""
    values = value if isinstance(value, tuple) else (value,)
    if isinstance(value, bool | str):
        return
    if any(abs(v) > MAX_MAGNITUDE for v in values):
        raise ConfigError(f"{where} {echo(value)} is beyond ±{MAX_MAGNITUDE:g}; check the units")
    if name not in _SIGNED:
        low_ok = (lambda v: v >= 0) if name in _MAY_BE_ZERO else (lambda v: v > 0)
        if not all(low_ok(v) for v in values):
            sign = "≥ 0" if name in _MAY_BE_ZERO else "positive"
            raise ConfigError(f"{where} must be {sign} (a physical amount), not {echo(value)}")
    if name in _RANGES and not value[0] < value[1]:
        raise ConfigError(f"{where} must be [low, high] with low < high, not {echo(value)}")


def _number(value: Any, where: str, kind: type) -> Any:
    """A finite int or float from a file value; strings, booleans and NaN are refused by name."""
    whole = kind is int
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(
            f"{where}: expected {'an integer' if whole else 'a number'}, got {echo(value)}"
        )
    if whole and not float(value).is_integer():
        raise ConfigError(f"{where}: expected an integer, got {echo(value)}")
    return kind(value)


def load_toml(
    path: str | Path, what: str, error: type[ConfigError] | None = None
) -> dict[str, Any]:
    """Read a TOML file; every way it can be unusable is one `error` naming the file and the fix.

    One reader for layouts, rig configs and run settings, so a directory, a binary file, a file
    without read permission or broken TOML get the same clear refusal wherever they are given.
    """
    error = error or ConfigError
    path = Path(path)
    if path.is_dir():
        raise error(f"{what} {path} is a folder; give a .toml file")
    text = read_input_text(path, what, error, fix="give a .toml file")
    return parse_toml(text, f"{what} {path}", error)


def _diff(a: Any, b: Any, prefix: str) -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out: list[str] = []
        for key in sorted(set(a) | set(b)):
            out += _diff(a.get(key), b.get(key), f"{prefix}.{key}" if prefix else key)
        return out
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        a, b = list(a), list(b)
    return [] if a == b else [f"{prefix}: {a} != {b}"]


DEFAULT_RIG = RigConfig()
