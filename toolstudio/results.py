"""`result.json` of `toolstudio optimize`: the one file every later step reads.

fabricate, execute, evaluate and the studio all start from a result directory, so its schema is
defined once here. Paths inside are relative to the directory, so a result can be moved whole.

A result directory is written whole or not at all (`write_directory`, result.json last, under
the directory's lock): a complete result.json means every file it names is the same run's.
Every result carries one `verdict` (`Verdict`), decided on confirmation trials of the wire a
person bends, trials that chose nothing, with how often it worked (`verdict_sentence`).
"""

from __future__ import annotations

import json
import math
import os
import shutil
from collections.abc import Callable, Sequence
from dataclasses import MISSING, asdict, dataclass, field, fields
from enum import StrEnum
from importlib import metadata
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from toolstudio.atomic import write_bytes
from toolstudio.config import RigConfig
from toolstudio.imaging import SUCCESS_CHAMFER, Image
from toolstudio.inputs import load_json
from toolstudio.layout import Layout
from toolstudio.outlock import hold, install, sibling

SCHEMA_VERSION = 2  # 2: the confirmation (per task and run) and the wire's sha256
READABLE_SCHEMAS = (1, 2)  # a version-1 result reads as one with no confirmation
CHECK_SUCCESS_RATE = 0.8  # fraction of a task's check trials that must end below SUCCESS_CHAMFER
CONFIRM_TRIALS = 10  # confirmation trials per task: fewer cannot tell 60 % from 95 %
# a task is confirmed when this share of them ends below SUCCESS_CHAMFER: the check's own rule,
# on trials that chose nothing
CONFIRM_SUCCESS_RATE = CHECK_SUCCESS_RATE
INTERVAL_Z = 1.645  # the success interval is Wilson's at 90 %


class Verdict(StrEnum):
    """The verdicts, best first: the made wire did its tasks on its confirmation trials, failed
    them (or could not be made as checked), has a task no tool can reach, or was stopped before
    the optimisation finished (the best answer so far, not confirmed)."""

    SUCCESS = "success"
    FAILED_CHECK = "failed_check"
    OUT_OF_REACH = "out_of_reach"
    CANCELLED = "cancelled"


SUCCESS, FAILED_CHECK, OUT_OF_REACH, CANCELLED = (
    Verdict.SUCCESS,
    Verdict.FAILED_CHECK,
    Verdict.OUT_OF_REACH,
    Verdict.CANCELLED,
)
VERDICTS = tuple(v.value for v in Verdict)
_WRITERS = {"toolstudio": "toolstudio", "torch": "torch", "viser": "viser", "rerun": "rerun-sdk"}


def wilson_interval(successes: int, n: int, z: float = INTERVAL_Z) -> tuple[float, float]:
    """Wilson's score interval of a success rate (90 % by default): honest at 0 and n of n,
    where the plain ± interval collapses to a point."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    lo, hi = max(0.0, centre - half), min(1.0, centre + half)
    return (0.0 if successes == 0 else lo), (1.0 if successes == n else hi)


@dataclass(frozen=True)
class Confirmation:
    """One task's confirmation trials: the made wire executed on fresh perturbations that no
    step of choosing the answer saw; executed d_chamfer [px] per trial.

    Why separate from the check: the check picks the best of many candidates on its trials, so
    the winner's score there is biased upwards (answers that passed 4–5 of 5 check trials
    succeeded on 12 of 20 fresh ones). Only trials that chose nothing say how often it works.
    """

    chamfers: tuple[float, ...]

    @property
    def n(self) -> int:
        return len(self.chamfers)

    @property
    def successes(self) -> int:
        return int(sum(c < SUCCESS_CHAMFER for c in self.chamfers))

    @property
    def rate(self) -> float:
        return self.successes / self.n if self.n else 0.0

    @property
    def interval(self) -> tuple[float, float]:
        return wilson_interval(self.successes, self.n)

    def passed(self, rate: float = CONFIRM_SUCCESS_RATE) -> bool:
        return self.n > 0 and self.rate >= rate - 1e-12

    def describe(self, what: str = "confirmation trials") -> str:
        """The one wording of a success rate, e.g. `9 of 10 confirmation trials (90 %, 65–98 %)`
        (Execute's fresh trials say it the same way, with `what` = "fresh trials")."""
        lo, hi = self.interval
        return (
            f"{self.successes} of {self.n} {what} "
            f"({100 * self.rate:.0f} %, {100 * lo:.0f}–{100 * hi:.0f} %)"
        )


@dataclass(frozen=True)
class ConfirmationRun:
    """What the confirmation of an answer hands to result.json (`run.confirm`).

    tasks: each task's confirmation, None where nothing was confirmed (cancelled, a task out of
    reach). problem: why the made wire fails whatever its trials say (it could not be made, or
    it is not the wire that was checked), one line; None when it can be trusted.
    """

    tasks: tuple[Confirmation, ...] | None
    wire_sha256: str | None
    settings: dict[str, Any]
    problem: str | None = None


def verdict_sentence(verdict: str, tasks: Sequence[TaskResult], why: str | None = None) -> str:
    """The one sentence of a verdict that the CLI, result.json, the studio, script, evaluate and
    fabrication all show: the verdict, then how often the made wire worked per task."""
    v = Verdict(verdict)
    if v is CANCELLED:
        return f"{v}: stopped early; the best answer so far, not confirmed"
    if v is OUT_OF_REACH:
        far = [t for t in tasks if not t.reachable]
        if not any(t.reach_reason for t in far):  # a result written before reasons were kept
            names = ", ".join(f"'{t.name}'" for t in far) or "a task"
            return f"{v}: task {names} is beyond any tool's reach"
        return f"{v}: " + "; ".join(t.out_of_reach() for t in far)
    confirmed = [(t.name, t.confirmation()) for t in tasks]
    parts = [
        (f"task '{name}' " if len(tasks) > 1 else "") + c.describe()
        for name, c in confirmed
        if c is not None
    ]
    body = "; ".join(parts) if parts else "no confirmation trials"
    return f"{v}: {body}" + (f" ({why})" if why else "")


def nearest_words(target: Sequence[float], nearest: Sequence[float] | None) -> str:
    """E.g. `nearest reachable target: (0.012, 0.294) m, 1.8 cm short of yours`."""
    if nearest is None:
        return "no target helps: the object's start itself is out of reach; move the start"
    short = math.dist(target, nearest) * 100
    return f"nearest reachable target: ({nearest[0]:.3f}, {nearest[1]:.3f}) m, {short:.1f} cm short of yours"


class ResultError(ValueError):
    """A result directory that is missing pieces or was written by something else."""


def writer_versions() -> dict[str, str | None]:
    """The versions of what wrote a result (None: not installed), so an old one can be traced."""
    out: dict[str, str | None] = {}
    for key, dist in _WRITERS.items():
        try:
            out[key] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[key] = None
    return out


def verdict_of(
    reachable: Sequence[bool],
    passed: Sequence[bool],
    cancelled: bool,
) -> Verdict:
    """The one verdict of an answer from its per-task reach and confirmation (see `Verdict`).

    Cancelled wins (the answer is only the best so far), then out of reach (no tool could do the
    task, whatever the check says), then a failed check.
    """
    if cancelled:
        return CANCELLED
    if not all(reachable):
        return OUT_OF_REACH
    if not all(passed):
        return FAILED_CHECK
    return SUCCESS


@dataclass(frozen=True)
class TaskCheck:
    """One task of the simulator check: its mean executed d_chamfer [px] and, where recorded,
    every trial's.

    A task passes when the trials end below `SUCCESS_CHAMFER` on average *and* on at least
    `CHECK_SUCCESS_RATE` of them. Why both: an evaluation calls a tool successful when 3 of its 5
    judging trials succeed, and a check that passed on the mean alone (one trial at 20 px, one
    at 170) let the closed loop stop on tools that then succeeded 1 time in 5. The optimiser's
    pick, the loop's stop, result.json's verdict, the studio and fabrication all ask this one
    rule. Results written before trials were recorded are judged on their mean.
    """

    mean: float
    trials: tuple[float, ...] | None = None

    def passed(
        self, success_chamfer: float = SUCCESS_CHAMFER, rate: float = CHECK_SUCCESS_RATE
    ) -> bool:
        if not self.mean < success_chamfer:
            return False
        if self.trials is None:
            return True
        return bool(self.trials) and bool(
            np.mean(np.asarray(self.trials) < success_chamfer) >= rate
        )

    @property
    def successes(self) -> int:
        """Trials below `SUCCESS_CHAMFER` (the mean's pass where no trial was recorded)."""
        if self.trials is None:
            return int(self.mean < SUCCESS_CHAMFER)
        return int(sum(c < SUCCESS_CHAMFER for c in self.trials))

    def describe(self) -> str:
        """Why it failed, in the words of the check."""
        out = f"executed d_chamfer {self.mean:.0f} px"
        if self.trials:
            below = sum(c < SUCCESS_CHAMFER for c in self.trials)
            out += f", {below} of {len(self.trials)} trials below {SUCCESS_CHAMFER:.0f} px"
        return out


def task_checks(stats: dict[str, Any] | None) -> list[TaskCheck] | None:
    """The simulator check recorded in a Solution's stats (or result.json's extra.stats), or
    None where nothing was checked."""
    means = (stats or {}).get("verified_chamfer")
    if not means:
        return None
    trials = (stats or {}).get("verified_trials") or [None] * len(means)
    return [
        TaskCheck(
            float("inf") if m is None else float(m),
            None if t is None else tuple(float(c) for c in t),
        )
        for m, t in zip(means, trials, strict=False)
    ]


def write_image(path: Path, image: NDArray) -> None:
    """An image written whole or not at all, failing loudly: `cv2.imwrite` returns False (no
    exception, no errno) on a full disk, so it is encoded in memory and written as bytes, and a
    full disk is the OSError every writer raises (`atomic.is_disk_full`)."""
    ok, encoded = cv2.imencode(Path(path).suffix or ".png", image)
    if not ok:
        raise OSError(f"could not encode the image {path}")
    write_bytes(path, encoded.tobytes())


def check_output_dir(
    directory: str | Path, force: bool = False, marker: str = "result.json", what: str = "result"
) -> Path:
    """Refuse an output directory before any work: an existing output (the directory holds
    `marker`) without `force`, other files (an output replaces its directory whole, so `--out .`
    must never wipe a folder), a file in the way, or a parent we cannot write (the temporary
    sibling goes there)."""
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise ResultError(f"--out {directory} is a file; give a directory")
    if (directory / marker).exists():
        if not force:
            raise ResultError(
                f"--out {directory} already holds a {what}; pass --force to replace it "
                "(the whole directory) or choose another directory"
            )
    elif directory.is_dir() and any(directory.iterdir()):
        raise ResultError(
            f"--out {directory} holds other files and no {what}; a {what} directory is "
            "replaced whole, so give a new or empty directory"
        )
    parent = directory.absolute().parent
    existing = next(p for p in (parent, *parent.parents) if p.exists())
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        raise ResultError(f"--out {directory}: {existing} is not writable; choose another place")
    return directory


def write_directory(
    directory: str | Path,
    write: Callable[[Path], Any],
    force: bool = True,
    marker: str = "result.json",
    what: str = "result",
) -> Path:
    """Fill a fresh temporary sibling with `write(tmp)`, then put it in place of `directory`.

    All under the directory's lock (`outlock.hold`: a caller that took it before its work keeps
    it; one writer at a time). An existing `directory` is replaced only with `force`, and only
    once the new one is complete (`outlock.install`); on any error the temporary sibling is
    removed and the old directory is left as it was.
    """
    directory = Path(directory)
    with hold(directory):
        check_output_dir(directory, force, marker, what)
        directory.parent.mkdir(parents=True, exist_ok=True)
        tmp = sibling(directory, "tmp")
        try:
            write(tmp)
            install(tmp, directory)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    return directory


@dataclass
class TaskResult:
    name: str
    start: list[float]
    target: list[float]
    theta_start: list[float]  # empty: refused, nothing was optimised
    theta_end: list[float]
    loss: float | None  # None: nothing was optimised (so nothing predicted either)
    predicted_chamfer: float | None
    feasible: bool = True  # the arm + tool at θ_start clear the object at `start`
    reachable: bool = True  # geometric reachability check passed
    predicted_success: bool = True  # the model predicts d_chamfer below the success threshold
    notes: list[str] = field(default_factory=list)
    checked_chamfer: float | None = None  # the simulator check's executed d_chamfer [px], if run
    # The made wire on its confirmation trials (None: not confirmed): the share below
    # SUCCESS_CHAMFER, its 90 % Wilson interval, and each trial's executed d_chamfer [px].
    success_rate: float | None = None
    success_interval: list[float] | None = None
    confirmation_trials: list[float] | None = None
    # Out of reach: why (`reach.check_task`), and the reachable target nearest to this one on
    # the line from the start (None: none there, the start itself is out of reach).
    reach_reason: str = ""
    nearest_target: list[float] | None = None

    def out_of_reach(self) -> str:
        """The one wording of an out-of-reach task: the reason, then where the target could be."""
        return f"task '{self.name}' is beyond any tool's reach: {self.reach_reason}; " + (
            nearest_words(self.target, self.nearest_target)
        )

    def confirmation(self) -> Confirmation | None:
        if self.confirmation_trials is None:
            return None
        return Confirmation(tuple(float(c) for c in self.confirmation_trials))

    def confirm(self, confirmation: Confirmation) -> None:
        """Record a confirmation (rate and interval derived from the trials, never apart)."""
        self.confirmation_trials = [float(c) for c in confirmation.chamfers]
        self.success_rate = confirmation.rate
        self.success_interval = list(confirmation.interval)


@dataclass
class OptimizeResult:
    mode: str  # "tool" | "trajectory" | "both"
    variant: str  # "toolstudio" | "paper"
    # file name of the 64×64 PNG, relative to the result directory; None: no tool, the run was
    # refused before optimising (`refused`)
    tool_image: str | None
    tasks: list[TaskResult]
    layout: dict[str, Any]
    rig: dict[str, Any]
    model: str
    seed: int
    batch: int
    iters: int
    loss: float | None  # None: nothing was optimised
    # candidates per iteration as used: the batch, or trajectory mode's own population (None:
    # a result written before it was recorded)
    population: int | None = None
    wire: str | None = None  # wire.json (relative) when the tool is a wire (given or fabricated)
    warnings: list[str] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)
    verdict: str = SUCCESS  # one of VERDICTS
    # The verdict in words (`verdict_sentence`): what the CLI prints last, the studio heads with.
    verdict_text: str = ""
    wire_sha256: str | None = None  # the made wire's geometry (`BendPlan.sha256`); None: no wire
    # How the verdict was reached: trials per task, seed, stream, the perturbation model, the
    # rate a task needs; None where nothing was confirmed (cancelled, out of reach, schema 1).
    confirmation: dict[str, Any] | None = None
    schema_version: int = SCHEMA_VERSION
    versions: dict[str, str | None] = field(default_factory=writer_versions)

    def save(self, directory: str | Path, tool: Image | None) -> Path:
        """tool.png (when there is a tool) then result.json into an existing directory (inside
        `write_directory`)."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        if self.tool_image is not None and tool is not None:
            write_image(directory / self.tool_image, (np.asarray(tool) > 0).astype(np.uint8) * 255)
        path = directory / "result.json"
        path.write_text(json.dumps(asdict(self), indent=2))
        return path

    @classmethod
    def load(cls, directory: str | Path) -> OptimizeResult:
        directory = Path(directory)
        path = directory / "result.json" if directory.is_dir() else directory
        fix = "run `toolstudio optimize ... --out DIR` (again) to write a complete result"
        data = load_json(path, "result", ResultError, fix)
        result = cls._from_dict(data, path, fix)
        if result.tool_image is not None and not (path.parent / result.tool_image).is_file():
            raise ResultError(f"{path} names {result.tool_image}, which is missing: {fix}")
        if result.wire and not (path.parent / result.wire).is_file():
            raise ResultError(f"{path} names {result.wire}, which is missing: {fix}")
        return result

    @classmethod
    def _from_dict(cls, data: Any, path: Path, fix: str) -> OptimizeResult:
        if not isinstance(data, dict):
            raise ResultError(f"{path} is not a toolstudio result.json: {fix}")
        if data.get("schema_version") not in READABLE_SCHEMAS:
            raise ResultError(
                f"{path} has schema_version {data.get('schema_version')!r}, not one of "
                f"{', '.join(map(str, READABLE_SCHEMAS))} (an older or foreign result): {fix}"
            )
        _check_keys(data, cls, path, fix)
        if data.get("verdict") not in VERDICTS:
            raise ResultError(
                f"{path}: verdict {data.get('verdict')!r} is not one of {', '.join(VERDICTS)}: {fix}"
            )
        tasks = data.pop("tasks")
        if not isinstance(tasks, list) or not tasks:
            raise ResultError(f"{path} has no tasks: {fix}")
        for t in tasks:
            _check_keys(t, TaskResult, path, fix, "a task")
        return cls(tasks=[TaskResult(**t) for t in tasks], **data)

    def tool(self, directory: str | Path) -> Image:
        directory = Path(directory)
        if not directory.is_dir():
            directory = directory.parent
        if self.tool_image is None:
            raise ResultError(
                f"{directory} holds no tool: {self.sentence}. Nothing was optimized, so there is "
                "nothing to fabricate or execute; move the target and optimize again"
            )
        img = cv2.imread(str(directory / self.tool_image), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise ResultError(f"tool image {directory / self.tool_image} is missing or unreadable")
        return (img > 127).astype(np.uint8)

    def rig_config(self) -> RigConfig:
        return RigConfig.from_dict(self.rig)

    def layout_obj(self) -> Layout:
        return Layout.from_dict(self.layout, self.rig_config())

    @property
    def succeeded(self) -> bool:
        return self.verdict == SUCCESS

    @property
    def refused(self) -> bool:
        """Refused before optimising (out of reach): no tool, no trajectory, no loss."""
        return self.tool_image is None

    @property
    def sentence(self) -> str:
        """`verdict_sentence` of this result (the recorded one; derived for schema 1)."""
        return self.verdict_text or verdict_sentence(self.verdict, self.tasks)


def _check_keys(data: Any, cls: type, path: Path, fix: str, what: str = "it") -> None:
    """Every required field present, nothing unknown: a result is complete or refused."""
    if not isinstance(data, dict):
        raise ResultError(f"{path}: {what} is not a JSON object: {fix}")
    known = {f.name: f for f in fields(cls)}
    required = [n for n, f in known.items() if f.default is f.default_factory is MISSING]
    missing = [k for k in required if k not in data]
    extra = sorted(set(data) - set(known))
    if missing:
        raise ResultError(f"{path}: {what} lacks {', '.join(missing)} (incomplete): {fix}")
    if extra:
        raise ResultError(f"{path}: {what} has unknown key(s) {', '.join(extra)}: {fix}")
    for name in _NUMBER_LISTS & set(data):  # fail here with the key's name, not inside numpy
        value = data[name]
        if not isinstance(value, list) or not all(
            isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
            for v in value
        ):
            raise ResultError(f"{path}: {what}'s {name} must be a list of finite numbers: {fix}")


_NUMBER_LISTS = frozenset({"start", "target", "theta_start", "theta_end"})
