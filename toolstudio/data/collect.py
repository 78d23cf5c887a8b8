"""The paper's data collection, steps (a)–(h), on any `Rig`, and the kept moves it yields.

Per tool: (a) arm to θ = 0, attach a new random tool; (b) tool image t; then attempts of
(c) random θ_start, move; (d) place the object clear of arm and tool; (e) s_start; (f) random
θ_end with ‖θ_start − θ_end‖₁ > θ_thre, move, every frame recorded; (g) s_end; (h) keep the move
while the tool still needs a move of its kind (changed: d_chamfer(s_start, s_end) ≥ d_thre) until
it has C_changed changed and C_unchanged unchanged moves, then the next tool. Surplus moves are
discarded, and so are moves with pathological events (object pinched, ejected, placed
overlapping) or whose object's centre left the task image; all of them are counted.

A tool gets at most `max_attempts` attempts, so a tool that never reaches its quotas (e.g. one
that can never touch an object) ends as *capped* with what it has, and is reported.

Determinism: every tool draws from seeds derived from (seed, tool) and every attempt from
(seed, tool, attempt), and a simulated attempt starts from a fresh pymunk world
(`SimRig.reset`), so it does not depend on the attempts before it. A tool's moves are therefore
the same whichever worker runs it, and a resumed tool continues at the attempt after its last
kept move with exactly the result an uninterrupted run has.

Speed on the simulator (a capability, `_ReplayFrames`, used only for a noiseless `SimRig`): during
a move only θ and the object's position are recorded per frame; task images are rendered
afterwards and only for the moves that are kept, with exactly the arm pose and object position of
each frame, so the frames are identical to recording them live. A move whose object never moved
is unchanged without rendering anything. Any other `Rig` records s at every frame during the
move (`_LiveFrames`), as a real camera must.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from toolstudio import paper
from toolstudio.collision import clearance_poses
from toolstudio.config import RigConfig
from toolstudio.data.records import MoveEntry, ToolEnd, ToolEntry
from toolstudio.data.sampling import (
    PlacementConfig,
    draw_pairs,
    place_object,
    random_theta,
    random_theta_end,
)
from toolstudio.geometry import task_frame
from toolstudio.imaging import Image, chamfer_pairs
from toolstudio.rig.base import Rig
from toolstudio.rig.sim import SimRig
from toolstudio.wire import FAMILY_MIX, Wire, random_wire

PATHOLOGICAL = ("pinched", "ejected", "overlap")
DISCARD_REASONS = (
    "surplus_changed",
    "surplus_unchanged",
    "pinched",
    "ejected",
    "overlap",
    "left_view",
    "no_placement",
)

RigFactory = Callable[[int], Rig]  # tool index → the rig to collect that tool on


@dataclass(frozen=True)
class CollectConfig:
    """The paper's collection constants (defaults) and this collector's own choices."""

    C_changed: int = paper.C_changed
    C_unchanged: int = paper.C_unchanged
    C_seq: int = paper.C_seq
    d_thre: float = paper.d_thre
    theta_thre: float = paper.theta_thre
    # Attempts per tool before it is ended as "capped": ≈ 20 are needed on the default rig, so
    # 200 only stops tools that (almost) never reach their quotas.
    max_attempts: int = 200
    placement: PlacementConfig = field(default_factory=PlacementConfig)
    family_mix: dict[str, float] = field(default_factory=lambda: dict(FAMILY_MIX))

    def __post_init__(self) -> None:
        if self.C_changed < 0 or self.C_unchanged < 0 or self.C_changed + self.C_unchanged == 0:
            raise ValueError("C_changed and C_unchanged must be ≥ 0 and not both 0")
        if self.C_seq < 0:
            raise ValueError("C_seq must be ≥ 0")
        if self.max_attempts < 1:
            raise ValueError("max_attempts must be ≥ 1")

    @property
    def moves_per_tool(self) -> int:
        return self.C_changed + self.C_unchanged

    @property
    def pairs_per_move(self) -> int:
        return 1 + self.C_seq

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> CollectConfig:
        data = dict(data)
        placement = PlacementConfig(**data.pop("placement", {}))
        return cls(placement=placement, **data)


@dataclass(frozen=True)
class ToolJob:
    """Where a tool's collection starts: from scratch, or resumed after its last kept move."""

    tool: int
    first_attempt: int = 0
    kept_changed: int = 0
    kept_unchanged: int = 0
    discarded: dict[str, int] = field(default_factory=dict)
    write_tool: bool = True  # False when the file already has the tool's T record


def tool_seed(seed: int, tool: int, *rest: int) -> np.random.SeedSequence:
    """The seed of everything random about one tool (rest = (1, attempt) for an attempt)."""
    return np.random.SeedSequence([seed, tool, *rest])


@dataclass(frozen=True)
class SimRigFactory:
    """A fresh `SimRig` per tool, its camera noise seeded from (seed, tool); picklable."""

    config: RigConfig
    seed: int

    def __call__(self, tool: int) -> Rig:
        cam_seed = int(tool_seed(self.seed, tool, 2).generate_state(1)[0])
        return SimRig(self.config, seed=cam_seed)


# --- frames: live (any rig) or replayed (noiseless simulator) ------------------------------------
@dataclass
class _Move:
    thetas: list[NDArray[np.float64]]
    positions: list[NDArray[np.float64] | None]
    images: list[Image | None]
    run_start: NDArray[np.int64] | None = None  # replay: first frame of each frame's still run


class _LiveFrames:
    """Records s at every frame while the arm moves: what a real camera has to do."""

    def __init__(self, rig: Rig) -> None:
        self.rig = rig

    def before_move(self) -> Image | None:
        return self.rig.task_image()

    def move(self, theta_end: NDArray[np.float64], s_start: Image | None) -> _Move:
        rig = self.rig
        rec = _Move([rig.arm.angles()], [rig.object_position()], [s_start])

        def on_frame(theta: NDArray[np.float64]) -> None:
            rec.thetas.append(np.array(theta, dtype=float))
            rec.positions.append(rig.object_position())
            rec.images.append(rig.task_image())

        rig.arm.move(theta_end, on_frame)
        return rec

    @staticmethod
    def still(rec: _Move) -> bool:
        """Known not to have moved the object (never claimed without a known position)."""
        return False

    def images(self, rec: _Move, ks: Iterable[int]) -> list[Image]:
        return [rec.images[k] for k in ks]  # type: ignore[misc]


class _ReplayFrames:
    """Noiseless SimRig: record θ and the object pose per frame, render what is needed afterwards.

    `SimRig.task_image` renders the world (arm at θ_k, object at p_k) and reuses the previous
    image while the object has not moved; `images` reproduces exactly that: the image of frame k
    is the one rendered at the first frame of its run of equal object positions, for that
    frame's arm pose and object position (`SimRig.render_task_images`, all of a move's frames in
    one batch). s_start is rendered only when it is needed (an object that never moved gives an
    unchanged move without any image).

    A move whose swept arm and wire provably stay clear of the object (clearance at densely
    sampled poses minus how far any point can travel between samples) is not simulated: the
    object stays exactly where it is, the arm ends at θ_end and the frame poses are the
    simulator's own interpolation. tests/test_collect.py checks the result against live frames.
    """

    samples = 96  # poses at which the swept clearance is checked
    safety = 0.002  # [m] on top of the travel bound (contact slop, rounding)

    def __init__(self, rig: Rig) -> None:
        self.rig = rig
        wire = rig.wire
        far = 0.0 if wire is None else float(np.linalg.norm(wire.points, axis=1).max())
        self._reach = (
            float(sum(rig.config.arm.link_lengths)) + far
        )  # any point's distance from base

    @staticmethod
    def applies(rig: Rig) -> bool:
        """A noiseless rig that draws states, with a disc: a square's image turns with it, and
        the frames keep where the object was, not how it was turned."""
        cfg = rig.config
        return rig.renders_states and cfg.camera.noise_sigma == 0 and cfg.object.shape == "circle"

    def before_move(self) -> Image | None:
        return None

    def move(self, theta_end: NDArray[np.float64], s_start: Image | None) -> _Move:
        rig = self.rig
        start, pos = rig.arm.angles(), rig.object_position()
        if pos is not None and self._stays_clear(start, theta_end, pos):
            n = rig.config.sim.frames_per_move
            delta = theta_end - start
            poses = start + delta * (np.arange(n + 1) / n)[:, None]  # SimWorld.move's frames
            rig.go_to(theta_end)
            return _Move(
                [start, *poses[1:]], [pos] * (n + 1), [s_start] + [None] * n, np.zeros(n + 1, int)
            )
        rec = _Move([start], [pos], [s_start])

        def on_frame(theta: NDArray[np.float64]) -> None:
            rec.thetas.append(theta)
            rec.positions.append(rig.object_position())

        rig.arm.move(theta_end, on_frame)
        rec.run_start = _run_starts(rec.positions)
        rec.images += [None] * (len(rec.thetas) - 1)
        return rec

    def _stays_clear(
        self, start: NDArray[np.float64], end: NDArray[np.float64], pos: NDArray[np.float64]
    ) -> bool:
        n = self.samples
        travel = self._reach * float(np.abs(end - start).sum()) / n
        rig, wire = self.rig.config, self.rig.wire
        # Most moves come close to the object: every 4th pose (the same θ values, so the same
        # gaps) usually shows it already, and the answer is the one all poses give.
        coarse = start + (end - start) * (np.arange(n // 4 + 1) * 4 / n)[:, None]
        if (
            n % 4 == 0
            and float(clearance_poses(rig, wire, coarse, pos).min()) <= travel + self.safety
        ):
            return False
        thetas = start + (end - start) * (np.arange(n + 1) / n)[:, None]
        gap = float(clearance_poses(rig, wire, thetas, pos).min())
        return gap > travel + self.safety

    @staticmethod
    def still(rec: _Move) -> bool:
        assert rec.run_start is not None
        return bool(rec.run_start[-1] == 0)

    def images(self, rec: _Move, ks: Iterable[int]) -> list[Image]:
        assert rec.run_start is not None
        ks = list(ks)
        todo = sorted({int(rec.run_start[k]) for k in ks if rec.images[rec.run_start[k]] is None})
        if todo:
            # The world as it was at those frames (arm at θ_j, object at p_j), drawn in one batch;
            # no physics runs here, so the world itself is left as it is.
            thetas = np.array([rec.thetas[j] for j in todo])
            positions = np.array([rec.positions[j] for j in todo], dtype=float)
            for j, image in zip(todo, self.rig.render_task_images(thetas, positions), strict=True):
                rec.images[j] = image
        return [rec.images[rec.run_start[k]] for k in ks]


def _run_starts(positions: list[NDArray | None]) -> NDArray[np.int64]:
    """Index of the first frame of each frame's run of bit-identical object positions."""
    out = np.zeros(len(positions), dtype=np.int64)
    for k in range(1, len(positions)):
        a, b = positions[k], positions[k - 1]
        same = a is not None and b is not None and a[0] == b[0] and a[1] == b[1]
        out[k] = out[k - 1] if same else k
    return out


# --- the procedure ---------------------------------------------------------------------------------
def _start_attempt(rig: Rig, noise_seed: np.random.SeedSequence) -> None:
    """An empty table; a simulator also starts from a fresh world (`SimRig.reset`), so that an
    attempt depends on its own seeds only, not on the attempts before it (pymunk's contact order
    depends on the space's history): resumed and parallel runs are bit-identical."""
    rig.reset(int(noise_seed.generate_state(1)[0]))


@dataclass
class Attempt:
    """What one attempt of (c)–(g) produced; `reason` is set when it was discarded."""

    reason: str | None
    changed: bool = False
    chamfer: float = 0.0


def collect_tool(
    rig: Rig, job: ToolJob, seed: int, cfg: CollectConfig
) -> Iterator[ToolEntry | MoveEntry | ToolEnd]:
    """Steps (a)–(h) for one tool: yields its ToolEntry, each kept MoveEntry, then its ToolEnd."""
    rc = rig.config
    rng_tool = np.random.default_rng(tool_seed(seed, job.tool, 0))
    wire = random_wire(rng_tool, rc, mix=cfg.family_mix)
    # (a) initial posture, new tool; (b) its image
    rig.remove_object()
    rig.go_to(np.zeros(rc.arm.n_joints))
    rig.attach_tool(wire)
    if job.write_tool:
        yield ToolEntry(job.tool, wire, rig.tool_image())
    frames = _ReplayFrames(rig) if _ReplayFrames.applies(rig) else _LiveFrames(rig)
    kc, ku = job.kept_changed, job.kept_unchanged
    total = dict.fromkeys(DISCARD_REASONS, 0)
    for k, v in job.discarded.items():
        total[k] = total.get(k, 0) + v
    since_kept = dict.fromkeys(DISCARD_REASONS, 0)
    attempt = job.first_attempt
    while (kc < cfg.C_changed or ku < cfg.C_unchanged) and attempt < cfg.max_attempts:
        rng = np.random.default_rng(tool_seed(seed, job.tool, 1, attempt))
        need = (kc < cfg.C_changed, ku < cfg.C_unchanged)
        _start_attempt(rig, tool_seed(seed, job.tool, 3, attempt))
        result, entry = _attempt(rig, wire, rng, cfg, frames, need)
        if entry is None:
            assert result.reason is not None
            since_kept[result.reason] += 1
            total[result.reason] += 1
        else:
            entry.tool, entry.kept, entry.attempt = job.tool, kc + ku, attempt
            entry.skipped = {k: v for k, v in since_kept.items() if v}
            since_kept = dict.fromkeys(DISCARD_REASONS, 0)
            if entry.changed:
                kc += 1
            else:
                ku += 1
            yield entry
        attempt += 1
    done = kc >= cfg.C_changed and ku >= cfg.C_unchanged
    yield ToolEnd(job.tool, "complete" if done else "capped", attempt, kc, ku, total)


# long: the paper's steps (c)-(h) of one attempt in order, read against the paper's list
def _attempt(
    rig: Rig,
    wire: Wire,
    rng: np.random.Generator,
    cfg: CollectConfig,
    frames: _LiveFrames | _ReplayFrames,
    need: tuple[bool, bool],
) -> tuple[Attempt, MoveEntry | None]:
    rc = rig.config
    theta_start = random_theta(rng, rc)
    theta_end = random_theta_end(rng, rc, theta_start, cfg.theta_thre)
    # (c) θ_start with the table empty; (d) the object
    rig.take_events()
    rig.go_to(theta_start)
    xy = place_object(rng, rc, wire, theta_start, theta_end, cfg.placement)
    if xy is None:
        return Attempt("no_placement"), None
    events = list(rig.place_object(xy))
    if "overlap" in events:
        rig.take_events()
        return Attempt("overlap"), None
    # (e) s_start; (f) the move, every frame; (g) s_end
    rec = frames.move(theta_end, frames.before_move())
    events += rig.take_events()
    for name in PATHOLOGICAL:
        if name in events:
            return Attempt(name), None
    known = [p for p in rec.positions if p is not None]
    if known and not task_frame(rc).contains(np.array(known)):
        return Attempt("left_view"), None
    n = len(rec.thetas)
    dts: dict[bytes, NDArray[np.float32]] = {}  # distance transforms, shared by both scorings
    if frames.still(rec):  # s_end is s_start: d_chamfer = 0
        d = 0.0
    else:
        s_start, s_end = frames.images(rec, [0, n - 1])
        d = float(chamfer_pairs(np.stack([s_start, s_end]), np.array([[0, 1]]), dts)[0])
    changed = d >= cfg.d_thre
    # (h) keep it only while this tool still needs a move of its kind
    if not need[0 if changed else 1]:
        return Attempt("surplus_changed" if changed else "surplus_unchanged", changed, d), None
    images = np.stack(frames.images(rec, range(n)))
    pairs = draw_pairs(rng, n, cfg.C_seq)
    pair_chamfer = chamfer_pairs(images, pairs, dts)  # pair 0 is (s_start, s_end): exactly d
    positions = np.array(
        [p if p is not None else (np.nan, np.nan) for p in rec.positions], dtype=float
    )
    entry = MoveEntry(
        tool=-1,
        kept=-1,
        attempt=-1,
        changed=changed,
        chamfer=d,
        thetas=np.array(rec.thetas, dtype=float),
        object_xy=positions,
        frames=images.astype(np.uint8),
        pairs=pairs,
        pair_chamfer=pair_chamfer.astype(np.float32),
        pair_changed=pair_chamfer >= cfg.d_thre,
    )
    return Attempt(None, changed, d), entry
