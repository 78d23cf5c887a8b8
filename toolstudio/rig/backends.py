"""The one place where commands and the studio choose a rig: `make_rig("sim" | "real" | "twin")`.

- sim: the pymunk rig (`SimRig`), no hardware;
- real: Dynamixel arm + RealSense camera + calibration, with a person in the loop
  (`toolstudio.rig.real`); needs a real-rig config file (configs/real-rig.example.toml);
- twin: the real backend's code, SDKs included, against the Dynamixel emulator and a simulated
  world rendered through `rs.software_device` (`toolstudio.rig.twin`); no person, no hardware.

Whatever goes wrong while opening the real or twin rig (a missing config, calibration, camera or
port, a servo that does not answer) is raised as one `RealRigError` whose message names the cause
and the fix, so a command turns it into a one-line error.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from toolstudio.config import ConfigError, RigConfig
from toolstudio.rig.base import Rig
from toolstudio.rig.real import Operator, RealRig, RealRigConfig, RealRigError, ToolTemplate

BACKENDS = ("sim", "real", "twin")
ENGINES = ("pymunk", "mujoco")  # the physics a simulated world runs on (`simulator`)
# Where --backend twin keeps its emulator logs, calibration and tool files (default: a temporary
# folder removed on close); tests use it to read the bus log of every command.
TWIN_DIR_ENV = "TOOLSTUDIO_TWIN_DIR"


def make_rig(
    backend: str,
    rig_config: RigConfig,
    *,
    real_config: RealRigConfig | str | Path | None = None,
    operator: Operator | None = None,
    seed: int | None = None,
    tool_template: ToolTemplate | None = None,
    **twin_options: Any,
) -> Rig:
    """The rig for `backend`; the caller owns it and must `close()` it (torque off).

    real_config: the real rig's options or the path of its TOML (required for "real"; for
        "twin" only its person-in-the-loop options count).
    operator: who attaches tools and places objects (default: the console for "real", the
        twin itself for "twin").
    tool_template: writes the 1:1 template shown with each tool a person is asked to attach
        (`toolstudio.fabricate.write_wire_template`; None: the wire's points only).
    twin_options: `open_twin_rig` keywords (workdir, time_scale, frame_rate, pose).
    """
    if backend == "sim":
        if twin_options:
            raise TypeError(f"the sim backend takes no options {sorted(twin_options)}")
        from toolstudio.rig.sim import SimRig

        return SimRig(rig_config, seed=seed)
    if backend not in BACKENDS:
        raise ValueError(f"backend {backend!r} is unknown; use one of {', '.join(BACKENDS)}")
    if backend == "real" and real_config is None:
        raise RealRigError(
            "the real backend needs the real rig's config file: pass --rig-config FILE (copy "
            "configs/real-rig.example.toml and set the arm config, camera and calibration)"
        )
    if backend == "real" and twin_options:
        raise TypeError(f"the real backend takes no options {sorted(twin_options)}")
    return _opening(
        backend,
        lambda: _open(
            backend, rig_config, real_config, operator, seed, tool_template, twin_options
        ),
    )


def _open(
    backend: str,
    rig_config: RigConfig,
    real_config: RealRigConfig | str | Path | None,
    operator: Operator | None,
    seed: int | None,
    tool_template: ToolTemplate | None,
    twin_options: dict[str, Any],
) -> RealRig:
    options = (
        real_config
        if isinstance(real_config, RealRigConfig) or real_config is None
        else RealRigConfig.load(real_config)
    )
    if backend == "real":
        from toolstudio.rig.real import open_real_rig

        assert options is not None
        return open_real_rig(rig_config, options, operator, tool_template=tool_template)
    from toolstudio.rig.twin.digital_twin import open_twin_rig

    if "workdir" not in twin_options and os.environ.get(TWIN_DIR_ENV):
        twin_options = {**twin_options, "workdir": os.environ[TWIN_DIR_ENV]}
    rig = open_twin_rig(rig_config, seed=seed, operator=operator, options=options, **twin_options)
    rig.tool_template = tool_template
    return rig


def _opening(backend: str, open_it: Callable[[], Rig]) -> Rig:
    from toolstudio.rig.calibration import CalibrationError
    from toolstudio.rig.dynamixel import DynamixelError
    from toolstudio.rig.realsense import CameraError
    from toolstudio.rig.twin.dxl_process import EmulatorError

    try:
        return open_it()
    except RealRigError:
        raise
    except (ConfigError, CalibrationError, CameraError, DynamixelError, EmulatorError) as exc:
        raise RealRigError(f"cannot open the {backend} rig: {exc}") from exc
    except OSError as exc:  # e.g. a port that exists but cannot be opened (permissions)
        raise RealRigError(f"cannot open the {backend} rig: {exc}") from exc


class LentRig:
    """A rig handed to code that closes what it is given, without closing the rig itself.

    Collection closes the rig of each tool when the tool is done (a fresh simulator per tool);
    a physical rig is one rig for the whole run, closed by whoever opened it.
    """

    def __init__(self, rig: Rig) -> None:
        self._rig = rig

    def close(self) -> None:
        """Nothing: the owner closes the rig."""

    def __getattr__(self, name: str) -> Any:
        rig = self.__dict__.get("_rig")
        if rig is None:
            raise AttributeError(name)
        return getattr(rig, name)


def lend(rig: Rig) -> Callable[[int], Any]:
    """A collection `rig_factory` that gives the same (physical) rig for every tool."""
    return lambda _tool: LentRig(rig)


def simulator(rig_config: RigConfig, engine: str = "pymunk") -> Rig:
    """A simulated rig on `engine`: pymunk (the simulator that trained the model) or MuJoCo (a
    second physics engine, `toolstudio.rig.mujoco`), for executions in a world."""
    if engine == "pymunk":
        from toolstudio.rig.sim import SimRig

        return SimRig(rig_config)
    if engine == "mujoco":
        from toolstudio.rig.mujoco import MujocoRig

        return MujocoRig(rig_config)
    raise ValueError(f"engine {engine!r} is unknown; use one of {', '.join(ENGINES)}")
