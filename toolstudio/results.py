"""`result.json` of `toolstudio optimize`: the one file every later step reads.

fabricate, execute, evaluate and the studio all start from a result directory, so its schema is
defined once here. Paths inside are relative to the directory, so a result can be moved whole.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from toolstudio.config import RigConfig
from toolstudio.imaging import Image
from toolstudio.layout import Layout


class ResultError(ValueError):
    """A result directory that is missing pieces or was written by something else."""


@dataclass
class TaskResult:
    name: str
    start: list[float]
    target: list[float]
    theta_start: list[float]
    theta_end: list[float]
    loss: float
    predicted_chamfer: float
    feasible: bool = True  # the arm + tool at θ_start clear the object at `start`
    reachable: bool = True  # geometric reachability check passed
    predicted_success: bool = True  # the model predicts d_chamfer below the success threshold
    notes: list[str] = field(default_factory=list)


@dataclass
class OptimizeResult:
    mode: str  # "tool" | "trajectory" | "both"
    variant: str  # "toolstudio" | "paper"
    tool_image: str  # file name of the 64×64 PNG, relative to the result directory
    tasks: list[TaskResult]
    layout: dict[str, Any]
    rig: dict[str, Any]
    model: str
    seed: int
    batch: int
    iters: int
    loss: float
    wire: str | None = None  # wire.json (relative) when the tool is a wire (given or fabricated)
    warnings: list[str] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)

    def save(self, directory: str | Path, tool: Image) -> Path:
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(directory / self.tool_image), (np.asarray(tool) > 0).astype(np.uint8) * 255)
        path = directory / "result.json"
        path.write_text(json.dumps(asdict(self), indent=2))
        return path

    @classmethod
    def load(cls, directory: str | Path) -> OptimizeResult:
        directory = Path(directory)
        path = directory / "result.json" if directory.is_dir() else directory
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError as exc:
            raise ResultError(
                f"{path} not found: run `toolstudio optimize ... --out DIR` first"
            ) from exc
        except json.JSONDecodeError as exc:
            raise ResultError(f"{path} is not valid JSON: {exc}") from exc
        missing = [k for k in ("mode", "tool_image", "tasks") if k not in data]
        if missing:
            raise ResultError(f"{path} lacks {', '.join(missing)}: not a toolstudio result.json")
        tasks = [TaskResult(**t) for t in data.pop("tasks")]
        return cls(tasks=tasks, **data)

    def tool(self, directory: str | Path) -> Image:
        directory = Path(directory)
        if not directory.is_dir():
            directory = directory.parent
        img = cv2.imread(str(directory / self.tool_image), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise ResultError(f"tool image {directory / self.tool_image} is missing or unreadable")
        return (img > 127).astype(np.uint8)

    def rig_config(self) -> RigConfig:
        return RigConfig.from_dict(self.rig)

    def layout_obj(self) -> Layout:
        return Layout.from_dict(self.layout, self.rig_config())
