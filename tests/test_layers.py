"""The import contract cannot go slack: every name it lists is a module of the package.

import-linter drops a layer written `(name)` when no such module exists, so a rename would lift
the rule without a word; these tests read the contract from pyproject.toml and hold each name
against the files under toolstudio/. They read files only (about 0.1 s in all).
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parent.parent
PACKAGE = REPO / "toolstudio"


def _contracts(text: str | None = None) -> list[dict[str, Any]]:
    config = tomllib.loads(text if text is not None else (REPO / "pyproject.toml").read_text())
    contracts: list[dict[str, Any]] = config["tool"]["importlinter"]["contracts"]
    return contracts


def _layer_names(contracts: list[dict[str, Any]]) -> list[str]:
    """Every name of every layer, as written (`a : b` and `a | b` are siblings of one layer)."""
    return [
        name.strip()
        for contract in contracts
        if contract["type"] == "layers"
        for layer in contract["layers"]
        for name in re.split(r"[|:]", layer)
    ]


def _exists(dotted: str) -> bool:
    """Whether `dotted` (toolstudio.x.y) is a module or a package of this checkout."""
    path = REPO.joinpath(*dotted.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def _problems(contracts: list[dict[str, Any]]) -> list[str]:
    """One line per optional or phantom name in the contracts; empty when all are real."""
    problems = []
    for name in _layer_names(contracts):
        if name.startswith("("):
            problems.append(f"layer {name} is optional: write it without parentheses")
        elif not _exists(f"toolstudio.{name}"):
            problems.append(f"layer {name}: there is no toolstudio/{name}(.py)")
    for contract in contracts:
        named = list(contract.get("modules", []))
        for rule in contract.get("ignore_imports", []):
            named += [side.strip() for side in rule.split("->")]
        problems += [f"{contract['name']}: no module {m}" for m in named if not _exists(m)]
    return problems


def test_every_name_in_the_contract_is_a_module_of_the_package() -> None:
    assert _problems(_contracts()) == []


def test_every_top_level_module_has_its_layer() -> None:
    """A new module or package outside every layer would be bound by no rule at all."""
    top = {p.stem for p in PACKAGE.glob("*.py") if p.stem != "__init__"}
    top |= {p.parent.name for p in PACKAGE.glob("*/__init__.py")}
    assert sorted(top - set(_layer_names(_contracts()))) == []


@pytest.mark.parametrize(
    ("before", "after", "problem"),
    [
        ('"hub",', '"(hub)",', "layer (hub) is optional"),
        ('"hub",', '"hub",\n    "train",', "layer train: there is no toolstudio/train"),
        ('"paper | scale",', '"paper | scales",', "layer scales: there is no"),
        ('"toolstudio.rig.mujoco",', '"toolstudio.rig.mujoko",', "no module toolstudio.rig.mujoko"),
    ],
)
def test_a_slack_contract_is_caught(before: str, after: str, problem: str) -> None:
    """The check itself can fail: an optional or phantom name written into the real contract."""
    text = (REPO / "pyproject.toml").read_text()
    assert before in text
    problems = _problems(_contracts(text.replace(before, after, 1)))
    assert any(problem in line for line in problems), problems
