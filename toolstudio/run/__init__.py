"""One optimisation run for every face: settings, the model, the run service.

from toolstudio.run import RunSettings, run_layout
outcome = run_layout(layout, RunSettings(iters=30), out="runs/push")
print(outcome.verdict)      # success | failed_check | out_of_reach | cancelled
"""

from toolstudio.run.confirm import Fabrication, fabricate_solution
from toolstudio.run.models import ModelError
from toolstudio.run.progress import AnswerSoFar, RunEvent
from toolstudio.run.service import (
    RunOutcome,
    check_reach,
    run_layout,
    screen_reach,
    unreachable,
)
from toolstudio.run.settings import RunSettings
from toolstudio.run.verdict import EXIT_CODES, exit_code, verdict_line

__all__ = [
    "EXIT_CODES",
    "AnswerSoFar",
    "Fabrication",
    "ModelError",
    "RunEvent",
    "RunOutcome",
    "RunSettings",
    "check_reach",
    "exit_code",
    "fabricate_solution",
    "run_layout",
    "screen_reach",
    "unreachable",
    "verdict_line",
]
