"""`toolstudio execute`: fabricated wire + optimised trajectory, executed in the pymunk rig."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from fabricate_fixtures import write_result
from readme_check import assert_self_describing

from toolstudio.cli import main
from toolstudio.config import DEFAULT_RIG
from toolstudio.execution_record import execute_result
from toolstudio.imaging import SUCCESS_CHAMFER
from toolstudio.results import OptimizeResult
from toolstudio.wire import Wire, rasterize

RIG = DEFAULT_RIG
WIRE_LENGTH = 0.12  # straight along link 2: arm + wire are one rod 0.37 m long
RHO = 0.32  # the object's distance from the base: beyond the links, on the wire
CONTACT = RIG.object.radius + RIG.tool.wire_diameter / 2


def polar(rho: float, phi: float) -> list[float]:
    """A point at distance rho from the base, phi from +y (counter-clockwise)."""
    return [-rho * math.sin(phi), rho * math.cos(phi)]


def push_result(directory: Path, theta_start: float, wire_file: str | None = None) -> Path:
    """A result whose one task sweeps the straight rod clockwise from θ_start to −20°."""
    start = polar(RHO, math.radians(10.0))
    # Geometry: the rod meets the object and carries it to the rod's final angle, the object's
    # centre one contact distance ahead of the rod's line.
    target = polar(RHO, math.radians(-20.0) - math.asin(CONTACT / RHO))
    rod = rasterize(Wire(np.array([[0.0, 0.0], [0.0, WIRE_LENGTH]])), RIG)
    theta_end = [math.radians(-20.0), 0.0]
    return write_result(
        directory, start, target, [theta_start, 0.0], theta_end, rod, "trajectory", wire_file
    )


def test_a_straight_wire_sweeps_the_object_to_where_geometry_puts_it(tmp_path: Path) -> None:
    report = execute_result(push_result(tmp_path, math.radians(30.0)), trials=3, seed=1)
    assert report["wire"]["source"] == "traced" and report["wire"]["bends"] == 0
    assert report["wire"]["length_m"] == pytest.approx(WIRE_LENGTH, abs=0.005)
    (task,) = report["tasks"]
    assert task["infeasible"] == 0
    phi = math.radians(-20.0)
    along, ahead = np.array(polar(1.0, phi)), np.array([math.cos(phi), math.sin(phi)])
    start = np.array(polar(RHO, math.radians(10.0)))
    for trial in task["details"]:
        final = np.array(trial["final_xy"])
        assert not trial["infeasible"]
        # Left on the rod's leading side, one contact distance from its line (plus the few mm
        # it coasts when the rod stops at full speed; never behind the rod) ...
        assert CONTACT - 0.001 < final @ ahead < CONTACT + 0.006
        # ... on the wire, not the links (and it was carried through the whole sweep).
        assert 0.25 < final @ along < 0.25 + WIRE_LENGTH
        swept = math.atan2(-final[0], final[1]) - math.atan2(-start[0], start[1])
        assert math.degrees(swept) == pytest.approx(
            -30.0 - math.degrees(math.asin(CONTACT / RHO)), abs=1.5
        )
    assert task["final_chamfer"]["mean"] < SUCCESS_CHAMFER
    assert task["success_rate"] == 1.0 and report["success_rate"] == 1.0
    assert len(task["final_chamfer"]["trials"]) == 3


def test_a_start_pose_on_top_of_the_object_is_infeasible(tmp_path: Path) -> None:
    report = execute_result(push_result(tmp_path, math.radians(10.0)), trials=2, seed=0)
    (task,) = report["tasks"]
    assert task["infeasible"] == 2 and report["infeasible"] == 2
    assert task["final_chamfer"]["events"] == ["overlap"]
    # Counted as "object not moved": the object stays (near) its start, far from the target.
    for trial in task["details"]:
        assert np.linalg.norm(np.array(trial["final_xy"]) - polar(RHO, math.radians(10.0))) < 0.004
    assert task["final_chamfer"]["mean"] > SUCCESS_CHAMFER and task["success_rate"] == 0.0


def test_execute_command_writes_the_execution_record_and_a_table(tmp_path: Path, capsys) -> None:
    result = push_result(tmp_path / "res", math.radians(30.0))
    out = tmp_path / "execution.json"
    args = ["execute", str(result), "--trials", "2", "--seed", "3", "--allow-failure"]
    assert main([*args, "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["schema_version"] == 2 and data["stream"] == "execute"
    task = data["tasks"][0]
    assert re.fullmatch(r"\d of 2 fresh trials \(\d+ %, \d+–\d+ %\)", task["success_text"])
    # the last line is the verdict in the optimiser's words, and a miss exits 3
    code = 0 if data["verdict"] == "success" else 3
    assert capsys.readouterr().out.strip().splitlines()[-1] == f"verdict: {data['verdict_text']}"
    assert main([*args[:-1], "--out", str(out)]) == code
    assert data["trials"] == 2 and data["seed"] == 3 and data["runs"] == 2
    fc = data["tasks"][0]["final_chamfer"]
    assert {"mean", "var", "trials"} <= set(fc) and len(fc["trials"]) == 2
    assert fc["var"] == pytest.approx(np.var(fc["trials"]))
    assert "infeasible" in data and "success_rate" in data
    printed = capsys.readouterr().out
    assert "task" in printed and "infeasible" in printed and str(out) in printed
    # Same seed, same trials: executions are reproducible.
    assert main([*args, "--out", str(out)]) == 0
    assert json.loads(out.read_text())["tasks"][0]["final_chamfer"]["trials"] == fc["trials"]


def test_execute_runs_a_given_or_fabricated_wire(tmp_path: Path) -> None:
    result = push_result(tmp_path / "res", math.radians(30.0))
    assert main(["fabricate", str(result), "--out", str(tmp_path / "fab")]) == 0
    report = execute_result(result, trials=1, wire_path=tmp_path / "fab" / "wire.json")
    assert report["wire"]["source"] == "given"
    stored = Wire(np.array([[0.0, 0.0], [0.0, 0.06], [0.0, WIRE_LENGTH]]))  # collinear points
    (tmp_path / "res" / "given.json").write_text(json.dumps(stored.to_json()))
    push_result(tmp_path / "res", math.radians(30.0), "given.json")
    as_given = execute_result(result, trials=1, as_given=True)
    assert as_given["wire"]["source"] == "as-given"
    assert len(as_given["wire"]["points"]) == 3
    fabricated = execute_result(result, trials=1)
    assert fabricated["wire"]["source"] == "given" and len(fabricated["wire"]["points"]) == 2


def test_execute_command_refuses_bad_input(tmp_path: Path, capsys) -> None:
    assert main(["execute", str(tmp_path / "missing")]) == 2
    assert "not found" in capsys.readouterr().err
    result = push_result(tmp_path / "res", math.radians(30.0))
    with pytest.raises(SystemExit) as refused:  # argparse's own refusal: the shared bound
        main(["execute", str(result), "--trials", "0"])
    assert refused.value.code == 2
    assert "--trials" in capsys.readouterr().err
    assert main(["execute", str(result), "--as-given"]) == 2
    assert "no wire of its own" in capsys.readouterr().err
    data = json.loads((result / "result.json").read_text())
    data["tasks"][0]["theta_start"] = [math.radians(80.0), 0.0]
    (result / "result.json").write_text(json.dumps(data))
    assert main(["execute", str(result)]) == 2
    err = capsys.readouterr().err
    assert "theta_start" in err and "outside the limits" in err
    assert not (result / "execution.json").exists()


def test_execute_beside_its_result_adds_itself_to_the_results_readme(tmp_path: Path) -> None:
    result = push_result(tmp_path / "res", math.radians(30.0))
    args = ["execute", str(result), "--trials", "1", "--allow-failure"]
    assert main(args) == 0
    record = json.loads((result / "execution.json").read_text())
    assert record["command"] == f"toolstudio {' '.join(args)}"
    readme = (result / "README.md").read_text()
    assert readme.startswith(f"# {OptimizeResult.load(result).sentence}\n")
    assert f"Executed (`execution.json`): {record['verdict_text']}" in readme
    assert_self_describing(result, f"{record['command']}  # execution.json")
