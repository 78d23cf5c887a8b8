"""The verdict on the answer being fabricated, so a failed answer never prints as a good one.

A wire can always be bent from a result, but a result whose answer failed its simulator check (or
was out of reach, or cancelled) is a tool that is not expected to do its task. Fabrication then
warns, records the verdict in wire.json, puts it on every template page and at the top of the
export's README, and leaves a file named after it (`FAILED-CHECK.txt`, ...) beside the outputs.

result.json's own `"verdict"` is used where it has one; older results are judged from what they
record of the check: a cancel warning, a task out of reach, the simulator check's executed
d_chamfer per task (`extra.stats.verified_chamfer`, and each trial's in `verified_trials`) by the
check's rule (`results.TaskCheck`). A result with no check recorded (the paper variant,
`--verify 0`) is "unchecked": not a failure, not a success.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from toolstudio.imaging import SUCCESS_CHAMFER
from toolstudio.results import TaskCheck, task_checks

VERDICTS = ("success", "failed_check", "out_of_reach", "cancelled", "unchecked")
FAILED = ("failed_check", "out_of_reach", "cancelled")
MARKERS = {v: v.upper().replace("_", "-") + ".txt" for v in FAILED}  # FAILED-CHECK.txt, ...
BANNERS = {
    "failed_check": "FAILED CHECK: the answer failed its simulator check - not expected to work",
    "out_of_reach": "OUT OF REACH: a task is out of the arm's reach - this wire cannot do it",
    "cancelled": "CANCELLED: the optimisation was cancelled - the best answer so far, unchecked",
}


@dataclass(frozen=True)
class Verdict:
    value: str  # one of VERDICTS
    reason: str  # one line, for people

    @property
    def failed(self) -> bool:
        return self.value in FAILED

    @property
    def headline(self) -> str:
        """The line that tops the README and every template page."""
        if self.failed:
            return f"{self.value.upper().replace('_', ' ')}: {self.reason}"
        return f"{self.value}: {self.reason}"

    @property
    def banner(self) -> str:
        """A line short enough for the top of a template page (the reason is in the README)."""
        return BANNERS.get(self.value, "")

    @property
    def marker(self) -> str | None:
        return MARKERS.get(self.value)


def _from_record(data: dict) -> Verdict | None:
    recorded = data.get("verdict")
    if isinstance(recorded, dict):
        recorded = recorded.get("verdict") or recorded.get("value")
    if recorded not in VERDICTS:
        return None
    reasons = {
        "success": "the answer passed its simulator check",
        "failed_check": "the answer failed its simulator check; this wire is not expected to do "
        "its task",
        "out_of_reach": "a task is out of the arm's reach; this wire cannot do it",
        "cancelled": "the optimisation was cancelled; this is the best answer so far, unchecked",
        "unchecked": "the answer was not checked in the simulator",
    }
    return Verdict(str(recorded), reasons[str(recorded)])


def verdict_of(result_dir: str | Path) -> Verdict:
    """The verdict of a result directory (or result.json), recorded or judged from its check."""
    path = Path(result_dir)
    path = path / "result.json" if path.is_dir() else path
    return verdict_of_record(json.loads(path.read_text()))


def verdict_of_record(data: dict) -> Verdict:
    """The verdict of a result's record (result.json's content), recorded or judged from its check."""
    recorded = _from_record(data)
    checked = task_checks(data.get("extra", {}).get("stats")) or [
        TaskCheck(float(t["checked_chamfer"]))
        for t in data.get("tasks", [])
        if t.get("checked_chamfer") is not None
    ]
    # result.json calls a prediction-only answer (the paper variant, --verify 0) a success when
    # the model predicts one; nothing executed it, so its wire is fabricated as unchecked.
    if recorded is not None and not (recorded.value == "success" and not checked):
        return recorded
    if any(str(w).startswith("cancelled") for w in data.get("warnings", [])):
        return Verdict(
            "cancelled", "the optimisation was cancelled; this is the best answer so far"
        )
    far = [t["name"] for t in data.get("tasks", []) if not t.get("reachable", True)]
    if far:
        return Verdict("out_of_reach", f"task(s) {', '.join(far)} out of the arm's reach")
    names = [t["name"] for t in data.get("tasks", [])]
    failed = [(n, c) for n, c in zip(names, checked, strict=False) if not c.passed()]
    if failed:
        worst = ", ".join(f"task {n}: {c.describe()}" for n, c in failed)
        return Verdict(
            "failed_check",
            f"the answer failed its simulator check ({worst}; a pass needs < "
            f"{SUCCESS_CHAMFER:.0f} px); this wire is not expected to do its task",
        )
    if checked:
        return Verdict("success", "the answer passed its simulator check")
    return Verdict("unchecked", "no simulator check recorded; run `toolstudio execute` to check")
