"""One RunSettings for every face, and the variants as strategy objects.

Each face (the CLI's flags, the studio's settings, a script's `settings` keys, the evaluation)
is checked field by field against `RunSettings`, so a new field that a face does not expose, or
a default that differs, fails here; trajectory mode's population is run for real (the shipped
model, the real optimiser) and read back from result.json.
"""

from __future__ import annotations

import argparse
import json
import re
from dataclasses import MISSING, fields
from pathlib import Path

import pytest

from toolstudio.layout import Layout
from toolstudio.optimize.variants import MODES, PAPER, TOOLSTUDIO, VARIANTS, variant_of
from toolstudio.run import RunSettings, run_layout
from toolstudio.run.settings import BOUNDS
from toolstudio.studio.state import ALIASES, NOT_SETTABLE, Settings, StudioError

ROOT = Path(__file__).resolve().parents[1]
LATERAL = ROOT / "layouts" / "push-lateral.toml"
# RunSettings fields that are no command-line flag of `toolstudio optimize`, and why.
NOT_FLAGS = {"perturbation": "the trial model is a world's (--world) or the default one"}


def _defaults() -> dict[str, object]:
    out = {}
    for f in fields(RunSettings):
        out[f.name] = f.default if f.default is not MISSING else f.default_factory()  # type: ignore[misc]
    return out


def _parser(command: str) -> argparse.ArgumentParser:
    import importlib

    module = importlib.import_module(f"toolstudio.commands.{command}")
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    return parser


def test_every_setting_is_a_flag_of_optimize_with_its_default() -> None:
    """A flag left out is None (RunSettings' default applies) or RunSettings' default itself."""
    actions = {a.dest: a for a in _parser("optimize")._actions}
    for name, default in _defaults().items():
        if name in NOT_FLAGS:
            continue
        assert name in actions, f"RunSettings.{name} has no --{name} flag"
        flag = actions[name].default
        assert flag is None or flag == default, f"--{name} defaults to {flag}, not {default}"
        choices = {"mode": MODES, "variant": VARIANTS}.get(name)
        if choices:
            assert tuple(actions[name].choices) == choices


def test_the_evaluation_shares_the_run_defaults() -> None:
    actions = {a.dest: a for a in _parser("evaluate")._actions}
    for name in ("batch", "iters", "seed", "verify", "rounds"):
        flag = actions[name].default
        assert flag is None or flag == _defaults()[name], name
    from toolstudio.evaluate.config import EvaluateConfig

    assert EvaluateConfig().run == RunSettings()  # one set of defaults and bounds
    made = EvaluateConfig().run_settings(PAPER.name, "tool")
    assert made == RunSettings(variant=PAPER.name, mode="tool")
    assert actions["iters"].type.bound == BOUNDS["iters"]  # the run's bound, no second one


def test_evaluate_alone_refuses_zero_iterations_and_says_why() -> None:
    """0 iterations is a run (the first candidates as they are), not an evaluation of what
    optimising buys: one rule, in `EvaluateConfig`, one line naming the fix."""
    from toolstudio.evaluate.config import EvaluateConfig, EvaluateError

    assert RunSettings(iters=0).iters == 0
    with pytest.raises(EvaluateError) as refused:
        EvaluateConfig(run=RunSettings(iters=0))
    message = str(refused.value)
    assert "\n" not in message and "give --iters 1 or more" in message
    assert EvaluateConfig(run=RunSettings(iters=1)).run.iters == 1


def test_the_help_says_each_variants_own_batch() -> None:
    help_text = _parser("optimize").format_help()
    for v in VARIANTS:
        assert f"{v} {variant_of(v).batch}" in " ".join(help_text.split())


def test_the_studio_settings_are_the_run_settings_plus_display_fields() -> None:
    assert issubclass(Settings, RunSettings)
    studio = Settings()
    defaults = _defaults() | {"batch": TOOLSTUDIO.batch}  # the panel shows a number
    for name, default in defaults.items():
        assert getattr(studio, name) == default, name
    assert studio.run_settings() == RunSettings(batch=TOOLSTUDIO.batch)
    settable = Settings.settable()
    for name in _defaults():
        assert name in settable or name in NOT_SETTABLE, f"the studio cannot set {name}"
    assert Settings().updated(iterations=5).iters == 5  # the panel's old name still works
    assert Settings().updated(variant=PAPER.name).batch == PAPER.batch


def test_every_studio_setting_has_a_widget_or_a_written_reason(untrained_toolnet, tmp_path) -> None:
    """The panel of a real viser server: each setting a script can set has a field there (or
    `NO_WIDGET` says why not), and the fields added for verify, confirm, Execute's trials and
    trajectory mode's population drive the studio's settings."""
    from toolstudio.studio.app import StudioApp
    from toolstudio.studio.controller import StudioController
    from toolstudio.studio.panels import NO_WIDGET

    c = StudioController(
        model=untrained_toolnet(0), layouts_dir=tmp_path / "layouts", recordings_dir=tmp_path
    )
    app = StudioApp(c, port=0)
    try:
        p = app.panel
        assert not set(p.widgets) & set(NO_WIDGET)
        assert set(p.widgets) | set(NO_WIDGET) == Settings.settable()
        for name, text in (("verify", "3"), ("confirm", "20"), ("trials", "7")):
            p.widgets[name].value = text
            assert getattr(c.settings, name) == int(text), name
        population = p.widgets["population"]
        assert population.value == "" and population.disabled  # mode both: not used
        c.set_settings(mode="trajectory")
        assert app.wait_drawn() and not population.disabled
        population.value = "5"
        assert c.settings.population == 5 and c.settings.run_settings().population_size == 5
        population.value = ""  # empty: the variant's share of the batch again
        assert c.settings.population is None
        c.set_settings(variant=PAPER.name)  # the paper variant has no population
        assert app.wait_drawn() and population.disabled
    finally:
        app.stop()
        c.close()


def test_script_keys_are_the_studio_settings() -> None:
    from toolstudio.commands.script import ACTIONS

    keys = set(ACTIONS["settings"].optional)
    assert keys == set(Settings.settable()) | set(ALIASES)


@pytest.mark.parametrize(("name", "value"), [("batch", 0), ("population", 5000), ("seed", -1)])
def test_one_bound_refuses_on_every_face(name: str, value: int) -> None:
    from toolstudio.optimize.optimizer import OptimizeError

    with pytest.raises(OptimizeError) as run_face:
        RunSettings(**{name: value})  # type: ignore[arg-type]
    with pytest.raises(StudioError) as studio_face:
        Settings().updated(**{name: value})
    assert str(run_face.value) == str(studio_face.value)
    assert str(run_face.value).startswith(f"{name} must be")


def test_no_variant_name_is_compared_outside_the_strategy() -> None:
    """`"paper" ==`, `!= "toolstudio"`, `in ("paper", ...)`: the question is the Variant's."""
    compare = re.compile(
        r"""(==|!=|\bin\b)\s*\(?["'](paper|toolstudio)["']|["'](paper|toolstudio)["']\s*(==|!=)"""
    )
    found = []
    for path in (ROOT / "toolstudio").rglob("*.py"):
        if path.name == "variants.py":
            continue
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if compare.search(line):
                found.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()}")
    assert not found, "\n".join(found)


def test_trajectory_mode_uses_and_records_its_own_population(tmp_path: Path) -> None:
    """The population is what the optimiser scores each iteration, and result.json says so;
    left out, it is the variant's share of the batch (as before: a quarter)."""
    import numpy as np

    from toolstudio.wire import random_wire

    layout = Layout.load(LATERAL)
    tool = random_wire(np.random.default_rng(0), layout.rig)
    sizes: dict[int | None, set[int]] = {}
    for population in (3, None):
        seen: set[int] = set()
        small = {"batch": 8, "iters": 1, "rounds": 1, "verify": 1, "device": "cpu"}
        settings = RunSettings(mode="trajectory", population=population, **small)  # type: ignore[arg-type]
        out = tmp_path / f"p{population}"

        def watch(state, seen=seen) -> bool:
            seen.add(len(state.tools))
            return False

        run_layout(layout, settings, out, tool=tool, on_iteration=watch)
        recorded = json.loads((out / "result.json").read_text())
        assert recorded["batch"] == 8
        assert recorded["population"] == settings.population_size
        sizes[population] = seen
    assert RunSettings(mode="trajectory", batch=8).population_size == 8 // 4
    assert sizes[3] != sizes[None]  # the population, not the batch, decides what is scored
