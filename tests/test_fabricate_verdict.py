"""Honest fabrication: a failed answer is fabricated as what it is, in every output."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from fabricate_fixtures import KNOWN, RIG, write_result
from lxml import etree

from toolstudio.cli import main
from toolstudio.fabricate import verdict_of
from toolstudio.wire import Wire, rasterize


def result_with(directory: Path, **changes) -> Path:
    """A one-task result whose result.json is then edited (verdict, confirmation, reach)."""
    image = rasterize(Wire(KNOWN["hook"][0]), RIG)
    write_result(directory, [0.1, 0.35], [0.0, 0.35], [0.5, 0.0], [-0.3, 0.0], image)
    path = directory / "result.json"
    data = json.loads(path.read_text())
    for key, value in changes.items():
        if key == "confirmation_trials":
            data["tasks"][0][key] = value
        elif key == "reachable":
            data["tasks"][0]["reachable"] = value
        else:
            data[key] = value
    path.write_text(json.dumps(data))
    return directory


MISSED = [150.0] * 7 + [20.0] * 3  # 3 of 10 below SUCCESS_CHAMFER
DONE = [20.0] * 9 + [150.0]  # 9 of 10


def test_a_failed_answer_is_fabricated_with_its_verdict_everywhere(tmp_path: Path, capsys) -> None:
    failed = result_with(tmp_path / "failed", confirmation_trials=MISSED, verdict="failed_check")
    out = tmp_path / "fab"
    assert main(["fabricate", str(failed), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    words = "FAILED CHECK: 3 of 10 confirmation trials (30 %, 13–56 %)"
    assert f"warning: {words} - this wire is not expected to do its task" in printed
    assert "FAILED-CHECK.txt" in printed
    wire = json.loads((out / "wire.json").read_text())
    assert wire["verdict"] == "failed_check" and wire["schema_version"] == 1
    assert wire["verdict_text"] == "failed_check: 3 of 10 confirmation trials (30 %, 13–56 %)"
    assert (out / "FAILED-CHECK.txt").read_text().startswith(words)
    readme = (out / "README.md").read_text().splitlines()
    assert readme[0].startswith(f"# {words}")
    for page in sorted(out.glob("template*.svg")):
        banner = etree.parse(str(page)).getroot().find(".//{*}text[@id='verdict']")
        assert banner is not None and banner.text.startswith(words)
    # The same directory re-fabricated from an answer that passed: no stale failure left, and
    # the success says how often, in the same words as result.json.
    passed = result_with(tmp_path / "passed", confirmation_trials=DONE, verdict="success")
    assert main(["fabricate", str(passed), "--out", str(out)]) == 0
    assert "FAILED" not in capsys.readouterr().out
    sentence = "success: 9 of 10 confirmation trials (90 %, 65–98 %)"
    assert json.loads((out / "wire.json").read_text())["verdict_text"] == sentence
    assert not (out / "FAILED-CHECK.txt").exists()
    assert (out / "README.md").read_text().startswith(f"# {sentence}")
    banner = etree.parse(str(out / "template.svg")).getroot().find(".//{*}text[@id='verdict']")
    assert banner is not None and banner.text == sentence


@pytest.mark.parametrize(
    ("changes", "verdict"),
    [
        ({"verdict": "cancelled"}, "cancelled"),
        ({"verdict": "out_of_reach", "reachable": False}, "out_of_reach"),
        ({"verdict": "failed_check", "confirmation_trials": MISSED}, "failed_check"),
        ({"verdict": "success", "confirmation_trials": DONE}, "success"),
        # the recorded verdict is read, never re-derived from the trials or the warnings
        ({"verdict": "out_of_reach", "confirmation_trials": DONE}, "out_of_reach"),
        ({"verdict": "success", "warnings": ["cancelled after iteration 12"]}, "success"),
    ],
)
def test_the_verdict_is_read_as_recorded(tmp_path: Path, changes, verdict) -> None:
    assert verdict_of(result_with(tmp_path / "r", **changes)).value == verdict


def test_an_unconfirmed_success_says_so_and_claims_no_rate(tmp_path: Path, capsys) -> None:
    out = tmp_path / "fab"
    recorded = result_with(tmp_path / "r", verdict="success")  # no confirmation recorded
    assert main(["fabricate", str(recorded), "--out", str(out)]) == 0
    assert "FAILED" not in capsys.readouterr().out
    wire = json.loads((out / "wire.json").read_text())
    assert wire["verdict"] == "success" and wire["confirmed"] is False
    assert "not confirmed" in (out / "README.md").read_text().splitlines()[0]
    assert not list(out.glob("*.txt"))
