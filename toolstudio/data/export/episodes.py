"""What the LeRobot writer writes, whatever it came from: episodes of (θ, object, images, action).

Three sources give episodes (a `.tsd` training set, an execution record, an experience file),
and one writer (`lerobot.write_source`) turns them into the v3 layout, so the layout has one
source of truth. A source without images (an execution record keeps none) gives state-only
episodes: LeRobot's features are whatever info.json declares, images included or not.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray


@dataclass
class Episode:
    """One episode: F frames of joint angles and object position, the commanded θ_end."""

    thetas: NDArray[np.float64]  # (F, n_joints) [rad]
    object_xy: NDArray[np.float64]  # (F, 2) [m], NaN where the source does not know it
    action: NDArray[np.float64]  # (n_joints,) the θ the arm was commanded to (every frame's)
    task: str  # LeRobot's task: the instruction the episode carries out
    meta: dict[str, Any] = field(default_factory=dict)  # the episodes file's own columns
    frames: NDArray[np.uint8] | None = None  # (F, S, S) 0/1 task images; None: state-only
    tool_image: NDArray[np.uint8] | None = None  # (S_t, S_t) 0/1

    @property
    def n_frames(self) -> int:
        return len(self.thetas)

    def state(self) -> NDArray[np.float32]:
        """Per frame (θ_1..θ_n, object x, object y): LeRobot's `observation.state`."""
        return np.concatenate([self.thetas, self.object_xy], axis=1).astype(np.float32)


@dataclass
class EpisodeSource:
    """Episodes in order and what info.json says of them.

    `image_size` / `tool_image_size` None: the episodes hold no images (state-only features).
    `episodes` is read once, so a large source can decode one episode at a time.
    """

    n_joints: int
    fps: float
    episodes: Iterable[Episode]
    info: dict[str, Any]  # info.json's "toolstudio" block (what the export came from)
    image_size: int | None = None
    tool_image_size: int | None = None

    @property
    def has_images(self) -> bool:
        return self.image_size is not None
