"""Worlds the model never saw: the rig a person really has, for the executions of a run.

A *world* is a rig that differs from the simulator that trained the model (its object, table,
arm, camera, physics) plus the errors a person's rig brings (`[errors]`: the trial model,
`execute.Perturbation`). `--world NAME|FILE` makes every execution of a run happen there: the
check that chooses, the closed loop that fine-tunes the model on what the world did, the
confirmation that decides the verdict, and `execute`. The model itself is still the layout's
and is used without refusal: that it was trained on another rig is the point of the exam.

A world file holds the same tables as a layout's `[rig]` (keys of the rig's `[object]`, `[arm]`,
`[camera]`, `[sim]`; what it leaves out is the layout's) and an `[errors]` table; a key it does
not know is refused with one line. The shipped worlds are in `toolstudio/worlds/` (docs/worlds.md).
"""

from __future__ import annotations

import copy
import importlib.util
import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from toolstudio.config import ConfigError, RigConfig, load_toml
from toolstudio.execute import Perturbation
from toolstudio.inputs import echo
from toolstudio.rig.backends import ENGINES

SHIPPED_DIR = Path(__file__).with_name("worlds")
_TOP = {"name", "description", "engine", "object", "arm", "camera", "sim", "errors"}
_RIG_TABLES = ("object", "arm", "camera", "sim")
# [errors] key → Perturbation field (and its scale): the file speaks of mm, the model of metres
_ERRORS = {
    "placement_mm": ("position", 1e-3),
    "friction": ("friction", 1.0),
    "mass": ("mass", 1.0),
    "diameter": ("diameter", 1.0),
    "bend_deg": ("bend_deg", 1.0),
    "straight_mm": ("straight_mm", 1.0),
    "springback": ("springback", 1.0),
    "tracking_deg": ("tracking_deg", 1.0),
    "camera_offset_mm": ("camera_offset", 1e-3),
    "camera_rotation_deg": ("camera_rotation_deg", 1.0),
    "backlash_deg": ("backlash_deg", 1.0),
}
_PAIRS = {  # [errors] keys that take two numbers, and what they look like
    "mass": "two factors like [0.7, 1.5]",
    "camera_offset_mm": "two numbers [x, y] in mm like [3.0, -2.0]",
}


class WorldError(ConfigError):
    """A world file or name that cannot be used; the message names the problem and the fix."""


@dataclass(frozen=True)
class World:
    """The rig the executions happen in, and the trial model there."""

    name: str
    rig: RigConfig  # the world's rig (the layout's, with the world's tables applied)
    perturbation: Perturbation
    description: str = ""
    overrides: dict[str, dict[str, Any]] | None = None  # the tables the file changed
    engine: str = "pymunk"  # the physics the executions run on (`rig.backends.ENGINES`)

    @staticmethod
    def engine_of(world: World | None) -> str:
        """The engine executions run on in `world` (None: the simulator that trained the model)."""
        return "pymunk" if world is None else world.engine

    def to_json(self) -> dict:
        """What result.json and the execution record say of the world."""
        return {
            "name": self.name,
            "description": self.description,
            "engine": self.engine,
            "rig": copy.deepcopy(self.overrides or {}),
            "errors": self.perturbation.to_json(),
        }


def world_rig_from_json(data: dict | None, base: RigConfig) -> RigConfig:
    """The rig of a world as `World.to_json` recorded it, on the rig `base` it was applied to
    (None: `base` itself): how a record is re-executed in the world it was made in."""
    if not data:
        return base
    return _apply(base, data.get("rig") or {})


def _apply(base: RigConfig, overrides: dict[str, dict[str, Any]]) -> RigConfig:
    """`base` with the world's tables laid over it, key by key."""
    merged = base.to_dict()
    for k, table in overrides.items():
        merged[k] = {**merged[k], **table}
    return RigConfig.from_dict(merged)


def shipped_worlds() -> list[str]:
    return sorted(p.stem for p in SHIPPED_DIR.glob("*.toml"))


def load_world(name_or_path: str | Path, base: RigConfig) -> World:
    """A shipped world by name, or a world file, applied to the layout's rig `base`."""
    text = str(name_or_path)
    path = Path(text)
    if not text.endswith(".toml") and path.suffix == "" and not path.exists():
        path = SHIPPED_DIR / f"{text}.toml"
        if not path.is_file():
            raise WorldError(
                f"--world {text!r} is neither a file nor a shipped world; give a .toml file or "
                f"one of {', '.join(shipped_worlds())}"
            )
    data = load_toml(path, "world", WorldError)
    return world_from_dict(data, base, where=f"world {path}", default_name=path.stem)


def world_from_dict(
    data: dict[str, Any], base: RigConfig, where: str = "world", default_name: str = "world"
) -> World:
    unknown = sorted(set(data) - _TOP)
    if unknown:
        raise WorldError(
            f"{where}: unknown key(s) {', '.join(unknown)}; a world has name, description and "
            f"the tables {', '.join(sorted(_TOP - {'name', 'description'}))}"
        )
    rig, overrides = _rig_of(data, base, where)
    errors = data.get("errors", {})
    if not isinstance(errors, dict):
        raise WorldError(f"{where}: [errors] must be a table, not {echo(errors)}")
    perturbation = _errors(errors, where)
    name = data.get("name", default_name)
    description = data.get("description", "")
    if not isinstance(name, str) or not name or not isinstance(description, str):
        raise WorldError(f"{where}: name and description must be text")
    engine = data.get("engine", "pymunk")
    if engine not in ENGINES:
        raise WorldError(f"{where}: engine {engine!r} is unknown; use one of {', '.join(ENGINES)}")
    if engine == "mujoco" and importlib.util.find_spec("mujoco") is None:
        raise WorldError(f"{where}: engine mujoco needs MuJoCo: pip install 'toolstudio[mujoco]'")
    return World(name, rig, perturbation, description, overrides, engine)


def _rig_of(
    data: dict[str, Any], base: RigConfig, where: str
) -> tuple[RigConfig, dict[str, dict[str, Any]]]:
    """The world's rig (its tables over `base`) and the tables it changed; checked by the rig's
    own builder, and a side given to a circle refused (it would be silently unused)."""
    for k in _RIG_TABLES:
        if k in data and not isinstance(data[k], dict):
            raise WorldError(f"{where}: [{k}] must be a table of keys, not {echo(data[k])}")
    overrides = {k: dict(data[k]) for k in _RIG_TABLES if k in data}  # keys: the rig's builder
    try:
        rig = _apply(base, overrides)
    except ConfigError as exc:
        raise WorldError(f"{where}: {exc}") from None
    if "side" in overrides.get("object", {}) and rig.object.shape != "square":
        raise WorldError(
            f'{where}: [object] side is the side of a square object; add shape = "square" '
            "or give the circle's diameter"
        )
    return rig, overrides


def _errors(table: dict[str, Any], where: str) -> Perturbation:
    unknown = sorted(set(table) - set(_ERRORS))
    if unknown:
        raise WorldError(
            f"{where}: [errors] has unknown key(s) {', '.join(unknown)}; known keys: "
            f"{', '.join(sorted(_ERRORS))}"
        )
    values = {f.name: getattr(Perturbation(), f.name) for f in fields(Perturbation)}
    for key, value in table.items():
        field_name, scale = _ERRORS[key]
        if key in _PAIRS:
            ok = isinstance(value, list) and len(value) == 2 and all(_finite(v) for v in value)
            if not ok:
                raise WorldError(
                    f"{where}: [errors] {key} must be {_PAIRS[key]}, not {echo(value)}"
                )
            values[field_name] = (float(value[0]) * scale, float(value[1]) * scale)
        elif not _finite(value):
            raise WorldError(f"{where}: [errors] {key} must be a finite number, not {echo(value)}")
        else:
            values[field_name] = float(value) * scale
    try:
        return Perturbation(**values)
    except ValueError as exc:
        raise WorldError(f"{where}: [errors] {exc}") from None


def _finite(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
