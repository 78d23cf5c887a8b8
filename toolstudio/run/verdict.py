"""What a verdict means to a shell: the exit code of `optimize`, `script` and `evaluate`.

A failed or unreachable answer is not a success, so a script or CI job that chains
`optimize && fabricate` stops there unless it says `--allow-failure`. A cancel (Ctrl-C) exits
130, the shell's code for SIGINT, whatever `--allow-failure` says; the best answer so far is
written first.
"""

from __future__ import annotations

from toolstudio.results import (
    CANCELLED,
    FAILED_CHECK,
    OUT_OF_REACH,
    SUCCESS,
    OptimizeResult,
    Verdict,
)

EXIT_CODES = {SUCCESS: 0, FAILED_CHECK: 3, OUT_OF_REACH: 4, CANCELLED: 130}
_MEANING = {
    SUCCESS: "the made wire did its task(s) on its confirmation trials",
    FAILED_CHECK: "the made wire failed its confirmation trials, or could not be made as checked",
    OUT_OF_REACH: "a task is beyond any tool's reach",
    CANCELLED: "stopped early; the best answer so far was kept",
}


def exit_code(verdict: str, allow_failure: bool = False) -> int:
    """0 for success (and for failures with `allow_failure`), else the verdict's code."""
    if verdict == CANCELLED:
        return EXIT_CODES[CANCELLED]
    return 0 if allow_failure else EXIT_CODES[Verdict(verdict)]


def verdict_line(result: OptimizeResult) -> str:
    """The CLI's last line: `verdict: ` and the result's one sentence (`verdict_sentence`),
    e.g. `verdict: success: 9 of 10 confirmation trials (90 %, 65–98 %)`."""
    return f"verdict: {result.sentence}"


def meaning(verdict: str) -> str:
    """What a verdict means, in a few words (the `--help` texts and the studio's notes)."""
    return _MEANING[Verdict(verdict)]


def worst_verdict(verdicts: list[str]) -> str:
    """The verdict of several answers (an evaluation's tasks, a script's runs): out of reach
    before a failed check before success; a cancel is the caller's to weigh."""
    for v in (OUT_OF_REACH, FAILED_CHECK, CANCELLED):
        if v in verdicts:
            return v
    return SUCCESS
