"""What executed candidates really did, as Tool-Net training samples.

An execution is a push like any collected move, so it is turned into samples the way collection
does (paper, "Data Collection for Tool-Net"): the whole move (s_start → s_end) plus C_seq random
sub-moves F_from < F_to of its frames, each also mirrored (Mirror(s), Mirror(t), −u), i.e.
2(1 + C_seq) samples per move. The closed loop (`closed_loop.py`) fine-tunes on them: exactly
the moves the optimiser believed in, with what happened instead.

Physics glitches that collection discards (pinched, ejected, an overlapping placement) are
skipped here too. Unlike collection, a move that pushes the object out of the view is kept: it
is exactly what the loop must learn, that the candidate the model believed in flings the object
away (the unseen-suite results were measured so).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from toolstudio import paper
from toolstudio.data.collect import PATHOLOGICAL
from toolstudio.data.sampling import draw_pairs
from toolstudio.imaging import blur_batch, chamfer, mirror
from toolstudio.rig.base import MoveRecord
from toolstudio.training.data import SplitArrays


@dataclass
class Experience:
    """Executed moves, kept as (s_initial, tool, u, s_final) samples in RAM.

    Small by nature (a loop executes tens of moves, 50 samples each), so no file is needed to
    fine-tune; `moves` counts what was executed, `len()` the samples it gave.
    """

    c_seq: int = paper.C_seq
    seed: int = 0
    s_initial: list[NDArray[np.uint8]] = field(default_factory=list)
    s_final: list[NDArray[np.uint8]] = field(default_factory=list)
    u: list[NDArray[np.float32]] = field(default_factory=list)
    tool_key: list[int] = field(default_factory=list)
    tools: list[NDArray[np.uint8]] = field(default_factory=list)
    moves: int = 0
    _keys: dict[bytes, int] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.u)

    def _tool(self, image: NDArray) -> int:
        img = (np.asarray(image) > 0).astype(np.uint8)
        key = np.packbits(img).tobytes()
        if key not in self._keys:
            self._keys[key] = len(self.tools)
            self.tools.append(img)
        return self._keys[key]

    def add(self, tool_image: NDArray, record: MoveRecord) -> None:
        """One executed move (θ and s at every frame) with the tool that made it."""
        n = len(record.thetas)
        if n < 2 or len(record.images) != n:
            return  # nothing was recorded (e.g. an infeasible start): nothing to learn
        if any(e in PATHOLOGICAL for e in record.events):
            return  # a physics glitch (pinched, tunnelled): collection discards these too
        rng = np.random.default_rng([self.seed, self.moves])
        self.moves += 1
        frames = np.stack([np.asarray(s, dtype=np.uint8) for s in record.images])
        thetas = np.stack([np.asarray(t, dtype=np.float32) for t in record.thetas])
        keys = (self._tool(tool_image), self._tool(mirror(tool_image)))
        for a, b in draw_pairs(rng, n, self.c_seq):
            u = np.concatenate([thetas[a], thetas[b]])
            for key, flip in zip(keys, (False, True), strict=True):
                s0, s1 = (mirror(frames[a]), mirror(frames[b])) if flip else (frames[a], frames[b])
                self.s_initial.append(s0)
                self.s_final.append(s1)
                self.u.append(-u if flip else u)
                self.tool_key.append(key)

    def arrays(self, c_blur: float = paper.C_blur) -> SplitArrays:
        """The samples as a training split (targets blurred like the dataset's)."""
        if not self.u:
            raise ValueError("no executed moves recorded yet")
        s_final = np.stack(self.s_final)
        s_initial = np.stack(self.s_initial)
        changed = np.array(
            [chamfer(a, b) >= paper.d_thre for a, b in zip(s_initial, s_final, strict=True)]
        )
        return SplitArrays(
            index=np.arange(len(self.u)),
            s_initial=s_initial,
            target=blur_batch(s_final, c_blur, np.float16),
            tool_key=np.asarray(self.tool_key, dtype=np.int64),
            u=np.stack(self.u).astype(np.float32),
            changed=changed,
            tools=np.stack(self.tools),
        )
