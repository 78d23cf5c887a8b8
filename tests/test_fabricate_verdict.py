"""Honest fabrication: a failed answer is fabricated as what it is, in every output."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from fabricate_fixtures import KNOWN, RIG, write_result
from lxml import etree

from toolstudio.cli import main
from toolstudio.execute import SUCCESS_CHAMFER
from toolstudio.fabricate import verdict_of
from toolstudio.wire import Wire, rasterize


def result_with(directory: Path, **changes) -> Path:
    """A one-task result whose result.json is then edited (check data, warnings, verdict)."""
    image = rasterize(Wire(KNOWN["hook"][0]), RIG)
    write_result(directory, [0.1, 0.35], [0.0, 0.35], [0.5, 0.0], [-0.3, 0.0], image)
    path = directory / "result.json"
    data = json.loads(path.read_text())
    if "verdict" not in changes:  # judged from the check data, as for a result without one
        data.pop("verdict", None)
    for key, value in changes.items():
        if key == "verified_chamfer":
            data["extra"] = {"stats": {"verified_chamfer": value}}
        elif key == "verified_trials":  # every trial's d_chamfer, its mean beside it
            means = [sum(t) / len(t) for t in value]
            data["extra"] = {"stats": {"verified_chamfer": means, "verified_trials": value}}
        elif key == "reachable":
            data["tasks"][0]["reachable"] = value
        else:
            data[key] = value
    path.write_text(json.dumps(data))
    return directory


def test_a_failed_answer_is_fabricated_with_its_verdict_everywhere(tmp_path: Path, capsys) -> None:
    failed = result_with(
        tmp_path / "failed", verified_chamfer=[SUCCESS_CHAMFER + 40], verdict="failed_check"
    )
    out = tmp_path / "fab"
    assert main(["fabricate", str(failed), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "warning: FAILED CHECK: the answer failed its simulator check" in printed
    assert "FAILED-CHECK.txt" in printed
    wire = json.loads((out / "wire.json").read_text())
    assert wire["verdict"] == "failed_check" and wire["schema_version"] == 1
    assert (out / "FAILED-CHECK.txt").read_text().startswith("FAILED CHECK:")
    readme = (out / "README.md").read_text().splitlines()
    assert readme[0].startswith("# FAILED CHECK: the answer failed its simulator check")
    for page in sorted(out.glob("template*.svg")):
        banner = etree.parse(str(page)).getroot().find(".//{*}text[@id='verdict']")
        assert banner is not None and banner.text.startswith("FAILED CHECK: the answer failed")
    # The same directory re-fabricated from an answer that passed: no stale failure left.
    passed = result_with(
        tmp_path / "passed", verified_chamfer=[SUCCESS_CHAMFER - 40], verdict="success"
    )
    assert main(["fabricate", str(passed), "--out", str(out)]) == 0
    assert "FAILED" not in capsys.readouterr().out
    assert json.loads((out / "wire.json").read_text())["verdict"] == "success"
    assert not (out / "FAILED-CHECK.txt").exists()
    assert (out / "README.md").read_text().startswith("# success: the answer passed")
    assert (
        etree.parse(str(out / "template.svg")).getroot().find(".//{*}text[@id='verdict']") is None
    )


@pytest.mark.parametrize(
    ("changes", "verdict"),
    [
        ({"warnings": ["cancelled after iteration 12"]}, "cancelled"),
        ({"reachable": False}, "out_of_reach"),
        ({"verified_chamfer": [SUCCESS_CHAMFER]}, "failed_check"),  # at the threshold: a failure
        # 80 px on average, but 3 of 5 trials below the threshold: fails (CHECK_SUCCESS_RATE 0.8)
        ({"verified_trials": [[20.0, 20.0, 60.0, 150.0, 150.0]]}, "failed_check"),
        ({"verified_trials": [[20.0, 20.0, 60.0, 90.0, 150.0]]}, "success"),  # 4 of 5
        ({}, "unchecked"),  # no check recorded (paper variant, --verify 0)
        # A verdict result.json records itself wins over what the check data would say.
        ({"verdict": "out_of_reach", "verified_chamfer": [10.0]}, "out_of_reach"),
        ({"verdict": {"verdict": "cancelled"}}, "cancelled"),
    ],
)
def test_the_verdict_is_read_or_judged_from_the_check(tmp_path: Path, changes, verdict) -> None:
    assert verdict_of(result_with(tmp_path / "r", **changes)).value == verdict


def test_an_unchecked_answer_is_recorded_without_a_failure(tmp_path: Path, capsys) -> None:
    out = tmp_path / "fab"
    recorded = result_with(tmp_path / "r", verdict="success")  # predicted, never executed
    assert main(["fabricate", str(recorded), "--out", str(out)]) == 0
    assert "FAILED" not in capsys.readouterr().out
    assert json.loads((out / "wire.json").read_text())["verdict"] == "unchecked"
    assert not list(out.glob("*.txt"))
