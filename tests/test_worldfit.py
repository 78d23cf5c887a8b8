"""fit-world fits more than a disc's size and frictions: a square's side and the gears' play.

Each test lets a shifted world stand in for the rig (`worldfit.stand_in`: its rig, its gears'
play, its servos' tracking error at every push) and checks that the fit brings the parameter
back and writes it to a world file that `--world` reads. Small grids and few probes (≈ 5 s
each on an idle 2-core machine): the point is that the parameter is searched and comes back.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from toolstudio.config import DEFAULT_RIG
from toolstudio.world import load_world, world_from_dict
from toolstudio.worldfit import (
    design_probes,
    fit_tracking,
    fit_world,
    stand_in,
    with_shape,
    world_toml,
)


def _fit_and_reload(truth, base, tmp_path: Path):
    probes = design_probes(base, 8)
    fit = fit_world(base, probes, stand_in(truth, probes), grid=3, refine=60)
    path = tmp_path / "fitted.toml"
    path.write_text(world_toml(fit.world))
    return fit, load_world(path, DEFAULT_RIG)


def test_fit_world_recovers_the_gears_play_of_worn_gears(tmp_path: Path) -> None:
    """worn-gears (2° of play) differs from the simulator in its gears only: the fit finds the
    play (the nominal simulator's pushes end mm away), and the file carries it in [errors]."""
    truth = load_world("worn-gears", DEFAULT_RIG)
    fit, back = _fit_and_reload(truth, DEFAULT_RIG, tmp_path)
    assert fit.fitted["backlash_deg"] == pytest.approx(2.0, abs=0.6)
    assert back.perturbation.backlash_deg == fit.fitted["backlash_deg"]
    assert back.perturbation.tracking_deg == fit.fitted["tracking_deg"]
    assert fit.cost_m < fit.nominal_cost_m


@pytest.mark.filterwarnings("error::pytest.PytestUnraisableExceptionWarning")
def test_fit_world_recovers_a_square_objects_side(tmp_path: Path) -> None:
    """A 46 mm square block (the simulator's object: a 40 mm disc): told the shape, the fit
    finds the side, and the world file reads back as that square."""
    truth = world_from_dict({"object": {"shape": "square", "side": 0.046}}, DEFAULT_RIG)
    base = with_shape(DEFAULT_RIG, "square")
    fit, back = _fit_and_reload(truth, base, tmp_path)
    assert fit.fitted["side"] == pytest.approx(0.046, abs=0.002)
    assert back.rig.object.shape == "square"
    assert back.rig.object.side == fit.fitted["side"]


def test_fit_tracking_reads_the_servos_error_off_the_residual() -> None:
    """sloppy-arm's servos stop within ±1.5° (the robust model's: ±0.5°): given the world's
    deterministic part exactly, the residual its pushes leave says which, from 8 pushes."""
    probes = design_probes(DEFAULT_RIG, 8)
    estimates = {}
    for name in ("sloppy-arm", "heavy"):  # tracking 1.5° and 0.5° (the default)
        truth = load_world(name, DEFAULT_RIG)
        estimates[name] = fit_tracking(truth, probes, stand_in(truth, probes))
    assert estimates["sloppy-arm"] == pytest.approx(1.5, abs=0.5)
    assert estimates["heavy"] == pytest.approx(0.5, abs=0.3)
