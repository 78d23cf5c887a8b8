"""What the studio is handed: the rig behind it, the world it executes in, tool files, and a
default trajectory.

Small pure helpers the controller calls and a user may call too (a notebook mounting a wire file
checks it the same way the panel does).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from toolstudio.config import RigConfig
from toolstudio.layout import Task
from toolstudio.rig.base import Rig
from toolstudio.studio.state import StudioError
from toolstudio.wire import Wire, WireError
from toolstudio.wire import load_tool_file as wire_tool_file

if TYPE_CHECKING:
    from toolstudio.world import World


def open_world(world: World | str | Path | None, config: RigConfig, backend: str) -> World | None:
    """The world the studio executes in (`toolstudio.world`), loaded against the studio's rig.

    A world is a simulated rig: with a physical backend it is refused. A world on another
    engine (MuJoCo) is refused too: the studio's live scene and camera are the pymunk
    simulator's drawing of its own state, which cannot show where MuJoCo put the object;
    `toolstudio optimize|execute --world` run such a world headless.
    """
    from toolstudio.world import World, WorldError, load_world

    if world is None:
        return None
    if backend != "sim":
        raise StudioError(f"--world is a simulated rig: drop --backend {backend}, or drop --world")
    try:
        opened = world if isinstance(world, World) else load_world(world, config)
    except WorldError as exc:
        raise StudioError(str(exc)) from exc
    if opened.engine != "pymunk":
        raise StudioError(
            f"world {opened.name!r} runs on {opened.engine}, which the studio's live scene cannot "
            f"show; run it with `toolstudio optimize|execute --world {opened.name}`"
        )
    return opened


def world_line(world: World | None, backend: str) -> str:
    """What the panel says of the world its executions happen in."""
    if world is not None:
        about = f": {world.description}" if world.description else ""
        return f"world: {world.name} (not the training simulator){about}"
    return "world: the training simulator" if backend == "sim" else f"world: the {backend} rig"


def make_rig(backend: str, config: RigConfig, **options: object) -> Rig:
    """The rig behind the studio; the studio itself never asks which one it got.

    `options` go to `toolstudio.rig.backends.make_rig` (e.g. real_config for --backend real).
    """
    from toolstudio.fabricate import write_wire_template
    from toolstudio.rig.backends import BACKENDS
    from toolstudio.rig.backends import make_rig as make_backend_rig
    from toolstudio.rig.real import RealRigError

    if backend not in BACKENDS:
        raise StudioError(f"backend {backend!r} is unknown; use one of {', '.join(BACKENDS)}")
    try:
        return make_backend_rig(
            backend,
            config,
            **{"tool_template": write_wire_template, **options},  # type: ignore[arg-type]
        )
    except RealRigError as exc:
        raise StudioError(str(exc)) from exc


def default_trajectory(rig: RigConfig, task: Task) -> NDArray[np.float64]:
    """u for tool mode with no earlier run: joint 1 sweeps its whole range towards the target.

    A sweep in the direction the object has to turn about the base is the simplest move that can
    push it there; joint 2 stays straight. Returns (2n,) = θ_start, θ_end [rad].
    """
    base = np.asarray(rig.arm.base)

    def bearing(xy: tuple[float, float]) -> float:
        d = np.asarray(xy) - base
        return float(np.arctan2(-d[0], d[1]))

    lo, hi = np.asarray(rig.arm.theta_min), np.asarray(rig.arm.theta_max)
    start, end = np.zeros(rig.arm.n_joints), np.zeros(rig.arm.n_joints)
    ccw = bearing(task.target) >= bearing(task.start)
    start[0], end[0] = (lo[0], hi[0]) if ccw else (hi[0], lo[0])
    return np.concatenate([start, end])


def load_tool_file(path: str | Path, rig: RigConfig) -> Wire | NDArray[np.uint8]:
    """A fixed tool for trajectory mode: a wire JSON, or a tool image PNG of the rig's size."""
    try:
        return wire_tool_file(path, rig)
    except WireError as exc:
        raise StudioError(f"tool file {exc}") from exc
