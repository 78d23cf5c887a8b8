"""How fabrication shows the verdict of the answer it makes, so a failed answer never prints as
a good one.

The verdict is result.json's own (`results.Verdict`, decided on the made wire's confirmation
trials) with its one sentence (`results.verdict_sentence`); fabrication never re-derives it. A
failed answer is still fabricated, as what it is: the sentence heads the README and every
template page, wire.json records it, and a file named after it (`FAILED-CHECK.txt`, ...) lies
beside the outputs. A success that was never confirmed (a result written before confirmation
trials, or past the run service) says so instead of claiming a rate.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from toolstudio.results import CANCELLED, FAILED_CHECK, OUT_OF_REACH, OptimizeResult, Verdict

MARKERS = {v: v.upper().replace("_", "-") + ".txt" for v in (FAILED_CHECK, OUT_OF_REACH, CANCELLED)}
_NOT_EXPECTED = {
    FAILED_CHECK: "this wire is not expected to do its task",
    OUT_OF_REACH: "this wire cannot do it",
    CANCELLED: "the best answer so far, unconfirmed",
}


@dataclass(frozen=True)
class VerdictStamp:
    """The verdict as fabrication stamps it on its outputs."""

    value: Verdict
    sentence: str  # `verdict_sentence`: "success: 9 of 10 confirmation trials (90 %, 65–98 %)"
    confirmed: bool  # a confirmation decided it (False: an older result, or none was run)

    @property
    def failed(self) -> bool:
        return self.value in MARKERS

    @property
    def headline(self) -> str:
        """The line that tops the README and every template page."""
        body = self.sentence.split(": ", 1)[-1]
        if self.failed:
            return f"{self.value.upper().replace('_', ' ')}: {body} - {_NOT_EXPECTED[self.value]}"
        if not self.confirmed:
            return (
                f"{self.value} (not confirmed): no confirmation trials recorded; run "
                "`toolstudio execute` on the result to measure how often this wire works"
            )
        return self.sentence

    @property
    def banner(self) -> str:
        return self.headline

    @property
    def marker(self) -> str | None:
        return MARKERS.get(self.value)


def stamp_of(result: OptimizeResult) -> VerdictStamp:
    confirmed = any(t.confirmation_trials is not None for t in result.tasks)
    return VerdictStamp(Verdict(result.verdict), result.sentence, confirmed)


def verdict_of(result_dir: str | Path) -> VerdictStamp:
    """The verdict of a result directory (or its result.json), as recorded there."""
    return stamp_of(OptimizeResult.load(result_dir))
