"""The evaluation protocol, its baselines, the oracle, the report and `toolstudio reproduce`.

Everything runs for real (Tool-Net forward/backward, pymunk executions, fabrication, files) at
tiny sizes: a ToolNet with fixed random weights (the protocol's mechanics do not depend on how
good the model is), batch 4, 3 iterations, 2 trials, 1–2 random tools, a few dozen oracle calls.
"""

from __future__ import annotations

import json
import shlex
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from readme_check import assert_self_describing

from toolstudio.checkpoint import save_checkpoint
from toolstudio.cli import main
from toolstudio.config import DEFAULT_RIG
from toolstudio.evaluate.baselines import random_tools
from toolstudio.evaluate.move_metric import score_move, summarize
from toolstudio.evaluate.oracle import OracleConfig, decode, run_oracle
from toolstudio.evaluate.protocol import EvaluateConfig, evaluate_layout, reexecute_entry
from toolstudio.evaluate.random_search import run_random_search
from toolstudio.evaluate.reproduce import (
    ReproduceConfig,
    collect_samples,
    reproduce,
    sample_layout,
)
from toolstudio.evaluate.sim_objective import do_nothing_chamfer
from toolstudio.evaluate.task_suite import (
    SuiteConfig,
    SuiteError,
    SuiteTask,
    build_suite,
    classify,
    is_hard,
    load_suite,
    oracle_success,
    save_suite,
)
from toolstudio.execute import SUCCESS_CHAMFER, execute_task
from toolstudio.layout import Layout
from toolstudio.model import ToolNet
from toolstudio.optimize.chain import fits
from toolstudio.optimize.reach import check_task
from toolstudio.results import VERDICTS, OptimizeResult
from toolstudio.run import RunSettings
from toolstudio.wire import Wire

LATERAL = """name = "tiny"
[[task]]
name = "a"
start = [-0.08, 0.38]
target = [0.08, 0.38]
"""
# one ordinary push and the out-of-reach pull of reach-far: a multi-task layout
MULTI = {
    "name": "two",
    "task": [
        {"name": "a", "start": [-0.07, 0.40], "target": [0.07, 0.40]},
        {"name": "far", "start": [0.10, 0.40], "target": [0.00, 0.28]},
    ],
}
TINY = EvaluateConfig(
    random_tools=2,
    trials=2,
    run=RunSettings(batch=4, iters=3, verify=1, rounds=2, seed=3),
    oracle_budget=12,
)


@pytest.fixture(scope="module")
def model(untrained_toolnet) -> ToolNet:
    return untrained_toolnet(0)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, model) -> Path:
    path = tmp_path_factory.mktemp("model") / "random.pt"
    return save_checkpoint(path, model, DEFAULT_RIG, {"note": "random weights, evaluate tests"})


@pytest.fixture(scope="module")
def single(tmp_path_factory, checkpoint) -> Path:
    """`toolstudio evaluate` on a one-task layout through the CLI, both variants."""
    d = tmp_path_factory.mktemp("single")
    layout = d / "tiny.toml"
    layout.write_text(LATERAL)
    out = d / "eval"
    argv = ["evaluate", str(layout), "--model", str(checkpoint), "--random-tools", "2"]
    argv += ["--trials", "2", "--seed", "3", "--variant", "both", "--batch", "4", "--iters", "3"]
    argv += ["--rounds", "1"]
    argv += ["--verify", "1", "--oracle-budget", "12", "--device", "cpu", "--out", str(out)]
    assert main([*argv, "--allow-failure"]) == 0  # random weights: any verdict
    return out


@pytest.fixture(scope="module")
def multi(tmp_path_factory, model) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("multi")
    doc = evaluate_layout(model, Layout.from_dict(MULTI), replace(TINY, oracle_budget=0), out, "m")
    return out, doc


def _entries(task: dict) -> list[dict]:
    out = [*task["variants"].values(), *task["random"]]
    out += [task[k] for k in ("oracle", "random_search") if k in task]
    return out


def test_without_a_model_each_variant_optimizes_with_its_own_shipped_model(tmp_path) -> None:
    layout = tmp_path / "tiny.toml"
    layout.write_text(LATERAL)
    out = tmp_path / "eval"
    argv = ["evaluate", str(layout), "--random-tools", "0", "--trials", "1", "--variant", "both"]
    argv += ["--batch", "2", "--iters", "1", "--rounds", "1", "--verify", "0"]
    argv += ["--oracle-budget", "0", "--out", str(out), "--allow-failure"]
    assert main(argv) == 0
    doc = json.loads((out / "evaluate.json").read_text())
    assert doc["variant_models"] == {
        "toolstudio": "shipped (toolnet-default.pt)",
        "paper": "shipped (toolnet-paper.pt)",
    }
    for variant, name in doc["variant_models"].items():  # and the runs really used them
        (result,) = out.glob(f"tools/{variant}-*/optimize/result.json")
        assert json.loads(result.read_text())["model"] == name
    assert (out / "README.md").read_text().startswith(f"# verdict: {doc['verdict']}\n")
    assert_self_describing(out, shlex.join(["toolstudio", *argv]))
    command = shlex.join(["toolstudio", *argv])  # each result inside says it too
    assert_self_describing(next(out.glob("tools/*/optimize")), command)


def test_evaluate_json_is_well_formed(single: Path) -> None:
    doc = json.loads((single / "evaluate.json").read_text())
    assert doc["seed"] == 3 and doc["model"].endswith("random.pt")
    assert doc["variants"] == ["toolstudio", "paper"]
    assert set(doc["variant_models"].values()) == {doc["model"]}  # --model serves every variant
    (task,) = doc["tasks"]
    assert task["name"] == "a" and task["reachable"] and task["scored"]
    for key in ("mean", "var", "success"):
        assert isinstance(task["optimized"][key], float)
    # the verdict: success only when the optimised tool succeeded on more than half its trials
    ok = task["optimized"]["success"] > 0.5
    assert task["verdict"] == doc["verdict"] == ("success" if ok else "failed_check")
    for name in ("optimize", "trajectory"):  # every result the protocol wrote is complete
        for result in single.glob(f"**/{name}/result.json"):
            assert OptimizeResult.load(result.parent).verdict in VERDICTS
    assert len(task["random"]) == 2 and all("mean" in e and "var" in e for e in task["random"])
    lay = Layout.from_dict(
        {"name": "x", "task": [{k: task[k] for k in ("name", "start", "target")}]}
    )
    assert task["initial_chamfer"] == pytest.approx(do_nothing_chamfer(lay.rig, lay.tasks[0]))
    assert task["do_nothing"]["mean"] == task["initial_chamfer"]
    assert task["model_picked"]["label"] in {e["label"] for e in task["random"]}
    picked = min(task["random"], key=lambda e: e["predicted_loss"])
    assert task["model_picked"]["label"] == picked["label"]
    # the search baselines spent their budget, plus the evaluation's trials
    assert task["oracle"]["search"]["calls"] == 12
    assert task["oracle"]["sim_calls"] == 12 + 2
    assert task["random_search"]["search"]["calls"] == 12
    report = (single / "report.md").read_text()
    assert "| a | Tool-Net optimized (toolstudio) |" in report
    assert "oracle: CMA-ES" in report and "success (< 100 px)" in report
    assert (single / "optimize-eval.png").stat().st_size > 10_000


def test_evaluate_numbers_are_recomputable_from_the_artefacts(single: Path) -> None:
    doc = json.loads((single / "evaluate.json").read_text())
    (task,) = doc["tasks"]
    for e in _entries(task):
        c = np.asarray(e["trial_chamfers"])
        assert len(c) == doc["trials"]
        assert e["mean"] == pytest.approx(c.mean()) and e["var"] == pytest.approx(c.var())
        assert e["success"] == pytest.approx(np.mean(c < doc["success_chamfer"]))
        again = reexecute_entry(single, e)  # a fresh simulator, from wire.json + execution.json
        np.testing.assert_allclose(again.chamfers, c, rtol=1e-9, atol=1e-6)
    # the optimised tool's executed wire is the fabricated one, not the optimiser's raw answer
    tool = doc["tools"]["toolstudio:a"]
    fabricated = Wire.load(single / tool["fabricated"])
    executed = Wire.load(single / task["optimized"]["wire"])
    np.testing.assert_allclose(executed.points, fabricated.points, atol=1e-6)


def test_random_tools_are_the_same_for_every_task(multi) -> None:
    out, doc = multi
    files = [json.loads((out / r["wire"]).read_text())["points"] for r in doc["random_tools"]]
    for task in doc["tasks"]:
        for r, e, pts in zip(doc["random_tools"], task["random"], files, strict=True):
            assert e["label"] == r["label"]
            assert json.loads((out / e["wire"]).read_text())["points"] == pts
    a = random_tools(DEFAULT_RIG, 3, seed=3)
    b = random_tools(DEFAULT_RIG, 3, seed=3)
    c = random_tools(DEFAULT_RIG, 3, seed=4)
    assert [w.points.tolist() for _, w in a] == [w.points.tolist() for _, w in b]
    assert [w.points.tolist() for _, w in a] != [w.points.tolist() for _, w in c]
    assert [label for label, _ in a] == ["a", "b", "c"]


def test_multitask_layout_gives_the_cross_table(multi) -> None:
    out, doc = multi
    cross = doc["cross"]["toolstudio"]
    assert cross["tools"] == ["a", "far", "all"] and cross["tasks"] == ["a", "far"]
    assert np.asarray(cross["mean"]).shape == (3, 2)
    for j, task in enumerate(doc["tasks"]):
        assert task["optimized"]["method"] == "toolstudio:all"
        assert cross["mean"][2][j] == task["optimized"]["mean"]
        assert cross["mean"][j][j] == task["optimized_alone"]["mean"]
    # the tool optimised for all tasks was optimised on both at once
    res = json.loads(
        (out / doc["tools"]["toolstudio:all"]["result_dir"] / "result.json").read_text()
    )
    assert [t["name"] for t in res["tasks"]] == ["a", "far"]


def test_out_of_reach_task_is_reported_not_scored(multi) -> None:
    out, doc = multi
    far = doc["tasks"][1]
    assert not far["reachable"] and not far["scored"] and "radial carry" in far["reach_reason"]
    from toolstudio.evaluate.report import write_report

    text = write_report(doc, out).read_text()
    assert "Task far is beyond any tool's reach" in text
    assert "not scored (out of reach)" in text
    assert "Tool optimized for each task alone vs for all tasks" in text


def test_oracle_improves_over_its_initial_guess() -> None:
    layout = Layout.load(Path(__file__).resolve().parents[1] / "layouts" / "pull-hook.toml")
    res = run_oracle(layout.rig, layout.tasks, OracleConfig(budget=30, seed=0))
    assert res.calls <= 30 and len(res.history) == res.calls
    assert res.best < res.initial
    assert res.history[-1] == pytest.approx(res.best) and np.all(np.diff(res.history) <= 0)
    res.wire.check_fits(layout.rig)
    rs = run_random_search(layout.rig, layout.tasks, 30, seed=0)
    assert rs.calls == 30 and rs.best <= rs.initial


def test_oracle_hands_every_executed_candidate_to_on_call() -> None:
    """A search's history is pre-training data (benchmarks/design_harvest.py): on_call must see
    each executed candidate once, with the score the search used, and no screened one."""
    layout = Layout.load(Path(__file__).resolve().parents[1] / "layouts" / "pull-hook.toml")
    seen: list[tuple[float, np.ndarray]] = []
    res = run_oracle(
        layout.rig,
        layout.tasks,
        OracleConfig(budget=20, seed=1),
        on_call=lambda wire, u, value: seen.append((value, np.array(u))),
    )
    assert len(seen) == res.calls == 20  # one task: one call per executed candidate
    assert min(v for v, _ in seen) == pytest.approx(res.best)
    best_u = min(seen, key=lambda s: s[0])[1]
    np.testing.assert_allclose(best_u, res.u)
    # the same search without the hook gives the same answer
    again = run_oracle(layout.rig, layout.tasks, OracleConfig(budget=20, seed=1))
    assert again.best == res.best and again.calls == res.calls


def test_oracle_decodes_only_rule_abiding_wires() -> None:
    rng = np.random.default_rng(0)
    for _ in range(50):
        chain, u = decode(rng.uniform(-1.5, 1.5, 6 + 4), DEFAULT_RIG, 1)
        assert chain.length <= DEFAULT_RIG.tool.max_length + 1e-9
        assert all(abs(t) <= DEFAULT_RIG.tool.max_bend_angle + 1e-9 for t in chain.turns)
        assert np.all(u >= DEFAULT_RIG.arm.theta_min[0] - 1e-12)
        assert np.all(u <= DEFAULT_RIG.arm.theta_max[0] + 1e-12)
        assert all(v >= DEFAULT_RIG.tool.min_straight - 1e-9 for v in chain.lengths)
        assert isinstance(fits(chain, DEFAULT_RIG), bool)


def test_cli_refuses_bad_input(tmp_path, checkpoint, capsys) -> None:
    layout = tmp_path / "tiny.toml"
    layout.write_text(LATERAL)
    base = ["evaluate", str(layout), "--model", str(checkpoint), "--out", str(tmp_path / "o")]
    with pytest.raises(SystemExit) as refused:  # argparse's own refusal: the shared bound
        main([*base, "--trials", "0"])
    assert refused.value.code == 2
    assert "argument --trials: must be a whole number in 1..1000" in capsys.readouterr().err
    assert main([*base, "--oracle-budget", "-1"]) == 2
    assert "--oracle-budget" in capsys.readouterr().err
    assert main(["evaluate", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "o")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_reproduce_writes_one_report(tmp_path, model) -> None:
    quick = ReproduceConfig.make(quick=True)
    cfg = replace(
        quick,
        data_tools=1,
        samples=2,
        sample_iters=2,
        evaluate=quick.evaluate.with_(random_tools=1, trials=1, iters=1, oracle_budget=0),
    )
    path = reproduce(model, tmp_path, cfg, "random weights")
    text = path.read_text()
    for heading in ('Fig. "predict"', "Samples 1–5", "optimize-transition", "Findings"):
        assert heading in text
    for name in ("push-far", "pull-hook", "push-lateral", "push-away", "reach-far"):
        assert (tmp_path / "evaluate" / name / "evaluate.json").exists()
    assert "beyond any tool's reach" in text  # reach-far
    cross = json.loads((tmp_path / "evaluate" / "reversed-pushes" / "evaluate.json").read_text())
    assert cross["cross"]["toolstudio"]["tools"] == ["a", "b", "all"]
    assert (tmp_path / "predict.png").exists() and (tmp_path / "optimize.png").exists()


def test_reproduce_optimises_each_sample_on_its_moves_own_frames(tmp_path) -> None:
    """The samples go through the run service, which renders a layout's task images: for the
    recorded moves those are the moves' own first and last frames, pixel for pixel."""
    from toolstudio.optimize.problem import Problem

    cfg = replace(ReproduceConfig.make(quick=True), data_tools=1, samples=3)
    samples = collect_samples(tmp_path, cfg, DEFAULT_RIG, lambda _m: None)
    assert len(samples) == 3
    for s in samples:
        images = Problem.from_layout(sample_layout(DEFAULT_RIG, s)).images
        np.testing.assert_array_equal(images.s_current[0], s.s_initial)
        np.testing.assert_array_equal(images.s_target[0], s.s_final)


def test_a_task_suite_is_seeded_classified_and_saved(tmp_path) -> None:
    cfg = SuiteConfig(
        shape=1, push=1, seed=5, random_wires=4, trajectories=2, oracle_budget=8, achievable=0.0
    )
    tasks = build_suite(DEFAULT_RIG, cfg)
    assert sorted(t.kind for t in tasks) == ["push", "shape"]
    for t in tasks:
        assert check_task(DEFAULT_RIG, t.task).reachable
        if t.kind == "shape":
            assert t.p_tool <= cfg.shape_p_tool
        else:
            assert t.p_tool >= cfg.push_p_tool and t.p_pair > 0
    assert build_suite(DEFAULT_RIG, cfg) == tasks  # seeded: the same suite every time
    save_suite(tasks, cfg, tmp_path / "suite.json")
    assert load_suite(tmp_path / "suite.json") == (tasks, cfg)
    # asking for more than the draws can find is refused, not judged on a short suite
    with pytest.raises(SuiteError, match=r"only 0 of 1 shape, 0 of 1 push tasks after 0 draws"):
        build_suite(DEFAULT_RIG, replace(cfg, max_draws=0))
    # a task no search achieves is dropped: it would test nothing about the optimiser
    strict = replace(cfg, achievable=1.01)
    assert classify(DEFAULT_RIG, tasks[0].task, strict, np.random.default_rng(0), "x") is None


def test_hard_tasks_are_possible_only_for_the_long_search(tmp_path) -> None:
    # Tiny budgets stand in for 400 and 20,000 calls; the definition is the same.
    cfg = SuiteConfig(
        shape=0, push=0, hard=1, seed=5, random_wires=4, trajectories=2, oracle_budget=4,
        hard_budget=80, achievable=0.6, max_draws=30,
    )  # fmt: skip
    (task,) = build_suite(DEFAULT_RIG, cfg)
    assert task.kind == "hard" and check_task(DEFAULT_RIG, task.task).reachable
    assert task.p_tool <= cfg.shape_p_tool
    assert task.oracle_success >= cfg.achievable  # the long search achieves it ...
    small, _, _ = oracle_success(DEFAULT_RIG, task.task, cfg.oracle_budget, cfg.seed)
    assert small < cfg.achievable  # ... the short one does not
    # the move that achieved it is kept, and it does what the suite says it does
    move = task.solution
    ex = execute_task(
        DEFAULT_RIG, Wire.from_json(move["wire"]), move["theta_start"], move["theta_end"],
        task.task, trials=5, seed=1,
    )  # fmt: skip
    assert np.mean(ex.chamfers < SUCCESS_CHAMFER) == task.oracle_success
    save_suite([task], cfg, tmp_path / "suite.json")
    assert load_suite(tmp_path / "suite.json") == ([task], cfg)
    # the definition, case by case: each condition alone rules a task out
    assert is_hard(0.0, 0.2, 0.8, cfg)
    assert not is_hard(0.1, 0.2, 0.8, cfg)  # random tools do it too often
    assert not is_hard(0.0, 0.8, 1.0, cfg)  # the short search already does it: a shape task
    assert not is_hard(0.0, 0.2, 0.4, cfg)  # nothing achieves it: dropped


def test_the_hard_move_metric_scores_a_kept_solution_as_the_suite_executed_it() -> None:
    cfg = SuiteConfig(
        shape=0, push=0, hard=1, seed=5, random_wires=4, trajectories=2, oracle_budget=4,
        hard_budget=80, achievable=0.6, max_draws=30,
    )  # fmt: skip
    (task,) = build_suite(DEFAULT_RIG, cfg)
    score = score_move(ToolNet().eval(), DEFAULT_RIG, task.task, task.solution, task.name)
    # the executed half re-runs the suite's own 5 perturbed trials: the same figures
    assert score.executed == pytest.approx(task.oracle_chamfer)
    assert score.executed_success == task.oracle_success
    assert 0 <= score.predicted < float("inf")
    summary = summarize([score, replace(score, predicted=SUCCESS_CHAMFER + 1)])
    assert summary["moves"] == 2
    assert summary["predicted_success"] == int(score.predicted < SUCCESS_CHAMFER)


def test_a_hard_suite_builds_alike_on_workers_and_resumes_from_its_journal(tmp_path) -> None:
    cfg = SuiteConfig(
        shape=0, push=0, hard=2, seed=5, random_wires=4, trajectories=2, oracle_budget=4,
        hard_budget=80, achievable=0.6, max_draws=30,
    )  # fmt: skip
    alone = build_suite(DEFAULT_RIG, cfg)
    journal = tmp_path / "suite.journal.jsonl"
    assert build_suite(DEFAULT_RIG, cfg, journal=journal, workers=2) == alone
    kept = journal.read_text().splitlines()
    assert json.loads(kept[0])["schema"] == "toolstudio-suite-journal/1"
    draws = [json.loads(line)["draw"] for line in kept[1:]]
    assert len(draws) == len(set(draws)) >= 2  # every verdict once, as it came
    # a stopped build resumes: nothing classified again, the same suite
    journal.write_text("\n".join(kept) + '\n{"draw": 99, "ta')  # a line cut short by a kill
    lines: list[str] = []
    assert build_suite(DEFAULT_RIG, cfg, log=lines.append, journal=journal) == alone
    assert lines[0].startswith(f"resuming: {len(draws)} draws already classified")
    # a journal of another build is refused, not mixed in
    with pytest.raises(SuiteError, match="journal of another suite build"):
        build_suite(DEFAULT_RIG, replace(cfg, seed=6), journal=journal)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d["tasks"][0].update(kind="Shape"), r"kind 'Shape' is not one of"),
        (lambda d: d["tasks"][0].update(start=[0.1, float("nan")]), r"not two finite numbers"),
        (lambda d: d["tasks"][0].update(target=[0.1, 0.2, 0.3]), r"not two finite numbers"),
        (lambda d: d["tasks"][0].update(p_tool="often"), r"corrupt"),
        (lambda d: d["tasks"].append(dict(d["tasks"][0])), r"repeats a name"),
        (lambda d: d.pop("config"), r"corrupt.*rebuild it"),
        (lambda d: d.update(tasks=[]), r"no tasks"),
        (lambda d: d.update(schema="other/1"), r"not a toolstudio task suite"),
    ],
)
def test_a_malformed_suite_file_is_refused_naming_the_problem(tmp_path, edit, message) -> None:
    task = SuiteTask("shape-00", "shape", (0.0, 0.3), (0.05, 0.35), 0.0, 0.0, 20.0, 1.0)
    save_suite([task], SuiteConfig(), tmp_path / "suite.json")
    doc = json.loads((tmp_path / "suite.json").read_text())
    edit(doc)
    (tmp_path / "suite.json").write_text(json.dumps(doc))
    with pytest.raises(SuiteError, match=message):
        load_suite(tmp_path / "suite.json")
