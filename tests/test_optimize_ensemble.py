"""The ensemble of Tool-Nets: it is the mean of its members, and every optimiser accepts it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from toolstudio.layout import Layout
from toolstudio.model import ToolNet
from toolstudio.optimize.ensemble import Ensemble
from toolstudio.optimize.optimizer import OptimizeConfig, Problem, optimize

ONE = {"name": "one", "task": [{"name": "a", "start": [-0.08, 0.38], "target": [0.08, 0.38]}]}


@pytest.fixture(scope="module")
def members(untrained_toolnet) -> list[ToolNet]:
    return [untrained_toolnet(0), untrained_toolnet(1)]


def test_the_ensemble_predicts_the_mean_of_its_members(members) -> None:
    ens = Ensemble(members).eval()
    s, t, u = torch.rand(3, 1, 64, 64), torch.rand(3, 1, 64, 64), torch.rand(3, 4) - 0.5
    with torch.no_grad():
        want = (members[0](s, t, u) + members[1](s, t, u)) / 2
        got = ens(s, t, u)
    assert torch.allclose(got, want, atol=1e-6)
    assert not torch.allclose(members[0](s, t, u), members[1](s, t, u))  # the mean means something


def test_the_ensemble_gives_gradients_to_u_and_t(members) -> None:
    ens = Ensemble(members).eval()
    t = torch.rand(2, 1, 64, 64, requires_grad=True)
    u = (torch.rand(2, 4) - 0.5).requires_grad_(True)
    ens(torch.rand(2, 1, 64, 64), t, u).sum().backward()
    assert t.grad is not None and torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0
    assert u.grad is not None and torch.isfinite(u.grad).all() and u.grad.abs().sum() > 0


def test_members_for_different_arms_are_refused() -> None:
    from toolstudio.model import ToolNetConfig

    with pytest.raises(ValueError, match="joints"):
        Ensemble([ToolNet(), ToolNet(ToolNetConfig(n_joints=3))])


@pytest.mark.parametrize("variant", ["paper", "toolstudio"])
def test_both_variants_optimize_with_an_ensemble(members, variant) -> None:
    problem = Problem.from_layout(Layout.from_dict(ONE))
    ens = Ensemble(members).eval()
    cfg = OptimizeConfig(variant=variant, batch=4, iters=2, verify=0)
    sol = optimize(ens, problem, cfg)
    assert np.isfinite(sol.loss) and sol.u.shape == (1, 4)
    assert not ens.training  # frozen_eval restored the mode it found


def test_optimize_accepts_comma_separated_models_as_an_ensemble(tmp_path) -> None:
    import json

    from toolstudio.checkpoint import shipped_model_path
    from toolstudio.cli import main

    shipped = [shipped_model_path("toolnet-default.pt"), shipped_model_path("toolnet-paper.pt")]
    if not all(p.exists() for p in shipped):
        pytest.skip("the shipped models are not there")
    layout = tmp_path / "one.toml"
    layout.write_text(
        'name = "one"\n[[task]]\nname = "a"\nstart = [-0.08, 0.38]\ntarget = [0.08, 0.38]\n'
    )
    args = ["optimize", str(layout), "--batch", "4", "--iters", "1", "--verify", "0"]
    args += ["--allow-failure"]  # one iteration: the ensemble's loading is what is tested
    models = ",".join(str(p) for p in shipped)
    assert main([*args, "--model", models, "--out", str(tmp_path / "ok")]) == 0
    assert json.loads((tmp_path / "ok" / "result.json").read_text())["tasks"][0]["name"] == "a"
    missing = f"{shipped[0]},{tmp_path / 'nope.pt'}"
    assert main([*args, "--model", missing, "--out", str(tmp_path / "bad")]) == 2
