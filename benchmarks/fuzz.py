"""The fuzzer's long run: many generated inputs of every command, failures counted by kind.

The strategies and the runner are the test suite's (`tests/fuzz_commands.py`,
`tests/fuzz_cases.py`); here every example runs, special files (a FIFO, /dev/zero) included,
and a failure is recorded instead of stopping the run. Prints one JSON object:

    PYTHONPATH=$PWD python benchmarks/fuzz.py --examples 200 [--commands optimize,train]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

TESTS = Path(__file__).resolve().parent.parent / "tests"
sys.path.insert(0, str(TESTS))
import os  # noqa: E402

os.environ.setdefault("TOOLSTUDIO_FUZZ_PROFILE", "long")

from bad_inputs import build_shared  # noqa: E402
from fuzz_cases import run_case, signature  # noqa: E402
from fuzz_commands import COMMANDS  # noqa: E402
from hypothesis import HealthCheck, given, settings  # noqa: E402


def fuzz(command: str, shared: dict[str, Path], examples: int) -> dict:
    """Run `examples` generated cases of `command`; outcomes and failures by signature."""
    kinds: Counter[str] = Counter()
    failures: dict[str, dict] = {}

    @settings(
        max_examples=examples, deadline=None, database=None, suppress_health_check=list(HealthCheck)
    )
    @given(COMMANDS[command](shared))
    def one(case) -> None:
        outcome, argv = run_case(case, shared["root"])
        kinds[outcome.kind] += 1
        if outcome.failed:
            entry = failures.setdefault(signature(outcome), {"count": 0, "example": argv})
            entry["count"] += 1

    one()
    return {"outcomes": dict(kinds), "failures": failures}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--examples", type=int, default=200, help="per command")
    parser.add_argument("--commands", default=",".join(COMMANDS))
    args = parser.parse_args()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as root:
        shared = build_shared(Path(root))
        per = {c: fuzz(c, shared, args.examples) for c in args.commands.split(",")}
    doc = {
        "examples_per_command": args.examples,
        "examples_run": sum(sum(r["outcomes"].values()) for r in per.values()),
        "failures": sum(len(r["failures"]) for r in per.values()),
        "wall_s": round(time.perf_counter() - t0, 1),
        "load": os.getloadavg(),
        "commands": per,
    }
    print(json.dumps(doc, indent=2, default=str))


if __name__ == "__main__":
    main()
