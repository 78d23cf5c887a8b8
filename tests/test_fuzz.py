"""The fuzzer: generated inputs of every real command end in one line and exit 2, or succeed.

Hypothesis draws layouts, rig and world tables, argument vectors and corrupted files
(`tests/fuzz_commands.py`) and runs each through the real CLI entry point in this process under
a time limit (a child process for a FIFO or /dev/zero), work stubbed (`tests/fuzz_cases.py`).
The property: exit 2 with exactly one `toolstudio CMD: error: ...` line on stderr and nothing
left in the scratch folder, or accepted; never a traceback, a hang or another exit code.

Profiles (TOOLSTUDIO_FUZZ_PROFILE): `ci` (the default) is derandomised and bounded, so the suite
is repeatable; `long` is what `benchmarks/fuzz.py` runs.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from bad_inputs import build_shared
from fuzz_cases import Case, FileSpec, run_case, signature
from fuzz_commands import COMMANDS
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

_QUIET = [HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much]
settings.register_profile(
    "ci",
    max_examples=6,
    derandomize=True,
    deadline=None,
    database=None,
    suppress_health_check=_QUIET,
    print_blob=False,
)
settings.register_profile(
    "long", max_examples=400, deadline=None, suppress_health_check=_QUIET, report_multiple_bugs=True
)
PROFILE = os.environ.get("TOOLSTUDIO_FUZZ_PROFILE", "ci")


def _flag(case: Case, flag: str) -> str | None:
    """The last value given to `flag` (the one argparse keeps)."""
    values = [case.argv[i + 1] for i, a in enumerate(case.argv[:-1]) if a == flag]
    return values[-1] if values else None


def in_profile(case: Case) -> bool:
    """The ci profile leaves out the special files (a FIFO, /dev/zero, ...): each runs in a child
    process, seconds each on a busy 2-core CPU; the long profile runs them all."""
    return PROFILE != "ci" or not case.special


@pytest.fixture(scope="module")
def shared(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return build_shared(tmp_path_factory.mktemp("fuzz-shared"))


_STRATEGIES: dict[tuple[str, Path], st.SearchStrategy[Case]] = {}


def _strategy(command: str, shared: dict[str, Path]) -> st.SearchStrategy[Case]:
    """The command's cases in this profile, built once per shared folder."""
    key = (command, shared["root"])
    if key not in _STRATEGIES:
        _STRATEGIES[key] = COMMANDS[command](shared).filter(in_profile)
    return _STRATEGIES[key]


@pytest.mark.parametrize("command", sorted(COMMANDS))
@settings(settings.get_profile(PROFILE))
@given(data=st.data())
def test_generated_input_is_one_line_exit_2_or_accepted(command, data, shared) -> None:
    case = data.draw(_strategy(command, shared), label="case")
    outcome, argv = run_case(case, shared["root"])
    assert not outcome.failed, f"{signature(outcome)}\nargv: {argv}\n{outcome.err[-1500:]}"


def _result_with(shared: dict[str, Path], text: bytes) -> Case:
    return Case(
        ["execute", "@@res", "--trials", "1", "--world", "slippery"],
        dirs={"res": (shared["result"], {"result.json": FileSpec("good", text)})},
    )


def test_execute_world_on_a_result_whose_rig_is_broken_is_one_line(shared) -> None:
    """Found by the fuzzer: `execute --world` on a result.json with `"rig": null` (or a rig
    table of the wrong type) was a ConfigError traceback, not one line."""
    import json

    doc = json.loads((shared["result"] / "result.json").read_text())
    for rig in (None, 3, {"arm": {"link_lengths": "long"}}):
        outcome, argv = run_case(
            _result_with(shared, json.dumps({**doc, "rig": rig}).encode()), shared["root"]
        )
        assert outcome.kind == "refused", f"{signature(outcome)}\n{argv}\n{outcome.err}"
        assert "rig" in outcome.err


@pytest.mark.parametrize("text", ['studio = 3\n[[step]]\naction = "optimize"\n', "step = [1]\n"])
def test_a_script_whose_tables_are_not_tables_is_one_line(shared, text: str) -> None:
    """Found while fuzzing script: `studio = 3` was a TypeError, `step = [1]` an AttributeError."""
    case = Case(["script", "@@s", "--no-record"], {"s": FileSpec("good", text.encode())})
    outcome, argv = run_case(case, shared["root"])
    assert outcome.kind == "refused", f"{signature(outcome)}\n{argv}\n{outcome.err}"
