"""The anytime run: its phases as events, the best checked answer before the loop ends, and
Cancel keeping it. Real optimiser, real pymunk check and confirmation, tiny settings, and an
untrained Tool-Net (its answers fail their check, so the closed loop goes on past round 1)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from toolstudio.layout import Layout
from toolstudio.optimize.state import Phase, PhaseName
from toolstudio.results import CONFIRM_TRIALS, OptimizeResult
from toolstudio.run import AnswerSoFar, RunSettings, run_layout
from toolstudio.studio.controller import StudioController
from toolstudio.studio.panels import running_headline
from toolstudio.studio.state import Progress

LAYOUT = Layout.from_dict(
    {"name": "anytime", "task": [{"name": "a", "start": [0.10, 0.38], "target": [-0.04, 0.40]}]}
)
TINY = {"batch": 4, "iters": 2, "verify": 2}


def test_the_best_checked_answer_is_told_before_the_next_round_starts(untrained_toolnet) -> None:
    """Round 1's answer, made and confirmed, arrives (with its verdict) before round 2's first
    iteration; every phase is told with its round; the run's end reuses that confirmation
    when round 1's answer stays the best."""
    events: list[Any] = []
    outcome = run_layout(
        LAYOUT,
        RunSettings(**TINY, rounds=2),
        model=untrained_toolnet(0),
        on_iteration=lambda s: events.append(("iteration", s.round)),
        on_event=events.append,
    )
    answers = [i for i, e in enumerate(events) if isinstance(e, AnswerSoFar)]
    round_2 = events.index(("iteration", 1))
    assert len(answers) == 1 and answers[0] < round_2
    answer = events[answers[0]]
    assert answer.round == 0 and answer.result.verdict in ("success", "failed_check")
    assert str(CONFIRM_TRIALS) in answer.result.sentence  # its rate: k of 10 trials
    phases = [(e.name, e.round) for e in events if isinstance(e, Phase)]
    checking, fine_tuning = PhaseName.CHECKING, PhaseName.FINE_TUNING
    confirming = PhaseName.CONFIRMING
    assert (checking, 0) in phases and (fine_tuning, 0) in phases
    assert (confirming, 0) in phases and (checking, 1) in phases
    # confirming round 1's answer comes before round 2, fine-tuning after the answer is told
    assert phases.index((confirming, 0)) < phases.index((fine_tuning, 0))
    if outcome.answer.stats["loop_round"] == 0:  # the same answer: the same verdict, once
        assert outcome.result.sentence == answer.result.sentence
        assert sum(1 for e in events if isinstance(e, Phase) and e.name is confirming) == (
            CONFIRM_TRIALS
        )


def test_cancel_after_the_first_checked_answer_keeps_it(untrained_toolnet, tmp_path) -> None:
    """Cancel pressed once the headline shows a confirmed answer: the run's answer is that one,
    whole (its tool, its made wire, its verdict), not an unconfirmed best so far."""
    c = StudioController(
        model=untrained_toolnet(0),
        layout=LAYOUT,
        layouts_dir=tmp_path / "layouts",
        recordings_dir=tmp_path / "recordings",
        record=False,
    )
    try:
        c.set_settings(batch=4, iterations=2, rounds=3)
        seen: list[AnswerSoFar] = []

        def cancel_on_answer(topic: str) -> None:
            answer = c.progress.answer
            if topic == "progress" and answer is not None and not seen:
                seen.append(answer)
                c.cancel()

        c.subscribe(cancel_on_answer)
        run = c.optimize(timeout=600)
    finally:
        c.close()
    assert seen, "no checked answer was told before the run ended"
    kept = seen[0]
    assert not run.cancelled and run.verdict == kept.result.verdict
    assert run.sentence == kept.result.sentence
    assert np.array_equal(run.tool, kept.tool) and run.wire is not None
    assert run.result.extra["stats"]["kept_on_cancel"] == {"round": kept.round}
    assert len(run.result.extra["stats"]["loop"]["rounds"]) == 1  # no round 2 was optimised
    assert any("keeping the best checked answer so far" in t for _l, t in c.messages)


@pytest.mark.parametrize(
    ("phase", "text"),
    [
        (None, "round 2 of 3 · optimizing: iteration 4 / 50"),
        (Phase(PhaseName.CHECKING, 1, 7, 30), "round 2 of 3 · checking: executed 7 / 30"),
        (
            Phase(PhaseName.FINE_TUNING, 1, 12, 40, 620),
            "round 2 of 3 · fine-tuning: step 12 / 40 on 620 samples",
        ),
        (Phase(PhaseName.CONFIRMING, 1, 3, 10), "round 2 of 3 · confirming: trial 3 / 10"),
    ],
)
def test_the_banner_names_each_phase_with_its_round(phase: Phase | None, text: str) -> None:
    p = Progress(iteration=55, iterations=3 * 51 - 1, rounds=3, round=1, phase=phase)
    assert p.banner == text
    assert text in running_headline("optimizing", p)


def test_a_phase_is_one_of_the_closed_set() -> None:
    """Each watcher words every phase (`studio.state._phase_words`), so a new name must be a
    `PhaseName` (and mypy then asks each watcher for its words), never a free string."""
    assert Phase("confirming", 0, 1, 10).name is PhaseName.CONFIRMING  # a recorded name reads
    with pytest.raises(ValueError, match="optimising"):
        Phase("optimising", 0, 1, 10)


def test_the_headline_shows_the_best_checked_answer_while_the_loop_goes_on() -> None:
    result = OptimizeResult(
        "both", "toolstudio", None, [], {}, {}, "m", 0, 4, 2, 0.1,
        verdict="failed_check",
        verdict_text="failed_check: 3 of 10 confirmation trials (30 %, 14–53 %)",
    )  # fmt: skip
    answer = AnswerSoFar(0, result, np.zeros((64, 64), np.uint8), None)
    p = Progress(rounds=3, round=1, phase=Phase(PhaseName.CHECKING, 1, 2, 30), answer=answer)
    html = running_headline("optimizing", p)
    assert "FAILED CHECK" in html and "best checked answer so far (round 1)" in html
    assert "3 of 10 confirmation trials" in html and "checking: executed 2 / 30" in html
