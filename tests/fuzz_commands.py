"""Generated command lines for the real commands (`tests/fuzz_cases.py` runs them).

Each `<command>(shared)` is a strategy of `Case`s: the command with the cheapest settings that
still reach its work, then up to three of its options with drawn values (later flags win, so a
drawn `--iters 0` replaces the cheap `--iters 1`), and the files it reads drawn intact or broken.
`shared` holds the good artefacts (`bad_inputs.build_shared`): a dataset, a result directory.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from bad_inputs import LAYOUT
from fuzz_cases import (
    FLOAT_ARGS,
    INT_ARGS,
    PLACE,
    VALUES,
    Case,
    FileSpec,
    files,
    json_edits,
    layouts,
    rig_tables,
    toml_text,
    worlds,
)
from hypothesis import strategies as st

from toolstudio.checkpoint import shipped_model_path

Opt = tuple[list[str], dict[str, FileSpec]]
SWITCH: st.SearchStrategy[Opt] = st.just(([], {}))
# TOML slots: what reads them is `config.load_toml` (layouts, --config, --rig, worlds, scripts)
TOML_SLOTS = ("layout", "config", "rig", "world", "script")


def val(strategy: st.SearchStrategy[str]) -> st.SearchStrategy[Opt]:
    return strategy.map(lambda v: ([v], {}))


def file_opt(name: str, spec: st.SearchStrategy[FileSpec]) -> st.SearchStrategy[Opt]:
    return spec.map(lambda f: ([PLACE + name], {name: f}))


def choice(*good: str) -> st.SearchStrategy[Opt]:
    return val(st.sampled_from([*good, "x", ""]))


def options(table: dict[str, st.SearchStrategy[Opt]]) -> st.SearchStrategy[Opt]:
    """Up to three of a command's options with drawn values (a switch has none)."""

    @st.composite
    def build(draw: st.DrawFn) -> Opt:
        argv: list[str] = []
        made: dict[str, FileSpec] = {}
        for flag in draw(st.lists(st.sampled_from(sorted(table)), max_size=3, unique=True)):
            values, new = draw(table[flag])
            argv += [flag, *values]
            made |= new
        return argv, made

    return build()


def toml_file(tree: st.SearchStrategy[dict[str, Any]], good: bytes) -> st.SearchStrategy[FileSpec]:
    """A TOML slot: mostly a generated document, sometimes a broken file."""
    generated = toml_text(tree).map(lambda text: FileSpec("good", text))
    return generated | generated | files(good)


def _read(path: Path) -> bytes:
    return path.read_bytes()


LAYOUT_FILE = toml_file(layouts(), LAYOUT.read_bytes())
WORLD_OPT = val(st.sampled_from(["slippery", "moon", ""])) | file_opt(
    "world", toml_file(worlds(), b"[object]\nmass = 0.05\n")
)
CONFIG = toml_file(
    st.dictionaries(
        st.sampled_from(["seed", "iters", "batch", "out", "epochs", "lr", "trials", "x"]),
        VALUES,
        max_size=3,
    ),
    b"seed = 1\n",
)


def case(argv: list[str], fixed: dict[str, FileSpec], opt: Opt, **dirs: Any) -> Case:
    return Case([*argv, *opt[0]], {**fixed, **opt[1]}, dirs)


def optimize(shared: dict[str, Path]) -> st.SearchStrategy[Case]:
    quick = ["--iters", "1", "--batch", "2", "--verify", "0", "--rounds", "1", "--device", "cpu"]
    table = {
        "--iters": val(INT_ARGS),
        "--batch": val(INT_ARGS),
        "--seed": val(INT_ARGS),
        "--verify": val(INT_ARGS),
        "--rounds": val(INT_ARGS),
        "--confirm": val(INT_ARGS),
        "--mode": choice("tool", "trajectory", "both"),
        "--variant": choice("toolstudio", "paper"),
        "--trajectory": val(st.lists(FLOAT_ARGS, max_size=5).map(",".join)),
        "--world": WORLD_OPT,
        "--force": SWITCH,
        "--config": file_opt("config", CONFIG),
        "--model": file_opt("model", files(_read(shipped_model_path()))),
    }
    return st.builds(
        lambda lay, opt: case(
            ["optimize", PLACE + "layout", "--out", "run", *quick], {"layout": lay}, opt
        ),
        LAYOUT_FILE,
        options(table),
    )


def evaluate(shared: dict[str, Path]) -> st.SearchStrategy[Case]:
    quick = ["--random-tools", "0", "--trials", "1", "--iters", "1", "--oracle-budget", "0"]
    table = {
        "--random-tools": val(INT_ARGS),
        "--trials": val(INT_ARGS),
        "--iters": val(INT_ARGS),
        "--oracle-budget": val(INT_ARGS),
        "--seed": val(INT_ARGS),
        "--batch": val(INT_ARGS),
        "--rounds": val(INT_ARGS),
        "--world": WORLD_OPT,
        "--variant": choice("toolstudio", "all"),
    }
    return st.builds(
        lambda lay, opt: case(
            ["evaluate", PLACE + "layout", "--out", "ev", *quick], {"layout": lay}, opt
        ),
        LAYOUT_FILE,
        options(table),
    )


def _result_json(shared: dict[str, Path]) -> st.SearchStrategy[FileSpec]:
    good = (shared["result"] / "result.json").read_bytes()
    edited = json_edits(json.loads(good)).map(lambda d: FileSpec("good", json.dumps(d).encode()))
    return st.just(FileSpec("good", good)) | edited | edited | files(good)


def execute(shared: dict[str, Path]) -> st.SearchStrategy[Case]:
    table = {
        "--trials": val(INT_ARGS),
        "--seed": val(INT_ARGS),
        "--world": WORLD_OPT,
        "--out": val(st.sampled_from(["ex.json", "res", "", "sub/ex.json"])),
        "--as-given": SWITCH,
        "--allow-failure": SWITCH,
        "--wire": file_opt("wire", files(b'{"points": [[0, 0], [0, 0.1]]}')),
    }
    return st.builds(
        lambda res, opt: case(
            ["execute", PLACE + "res", "--trials", "1"],
            {},
            opt,
            res=(shared["result"], {"result.json": res}),
        ),
        _result_json(shared),
        options(table),
    )


def fabricate(shared: dict[str, Path]) -> st.SearchStrategy[Case]:
    table = {
        "--springback": val(FLOAT_ARGS),
        "--bed": val(st.sampled_from(["220x220", "0x0", "axb", "-5x10", "1e9x1", "nanxnan", ""])),
        "--paper": choice("a4", "letter"),
        "--strict": SWITCH,
    }
    return st.builds(
        lambda res, opt: case(
            ["fabricate", PLACE + "res", "--out", "wire"],
            {},
            opt,
            res=(shared["result"], {"result.json": res}),
        ),
        _result_json(shared),
        options(table),
    )


def collect(shared: dict[str, Path]) -> st.SearchStrategy[Case]:
    table = {
        "--tools": val(INT_ARGS),
        "--workers": val(INT_ARGS),
        "--seed": val(INT_ARGS),
        "--c-changed": val(INT_ARGS),
        "--c-unchanged": val(INT_ARGS),
        "--c-seq": val(INT_ARGS),
        "--max-attempts": val(INT_ARGS),
        "--resume": SWITCH,
        "--force": SWITCH,
        "--shard": val(st.sampled_from(["0/2", "2/2", "1/0", "a", "-1/2", ""])),
        "--rig": file_opt("rig", toml_file(rig_tables(), b"[arm]\nlink_radius = 0.01\n")),
        "--preview": val(st.sampled_from(["p.png", "p.xyz", "", "sub/p.png"])),
    }
    base = ["collect", "--out", "new.tsd", "--tools", "1", "--workers", "1", "--no-progress"]
    return st.builds(lambda opt: case(base, {}, opt), options(table))


def train(shared: dict[str, Path]) -> st.SearchStrategy[Case]:
    table = {
        "--epochs": val(INT_ARGS),
        "--batch": val(INT_ARGS),
        "--lr": val(FLOAT_ARGS),
        "--val-fraction": val(FLOAT_ARGS),
        "--seed": val(INT_ARGS),
        "--c-add": val(INT_ARGS),
        "--c-del": val(INT_ARGS),
        "--threads": val(INT_ARGS),
        "--noise": choice("paper", "none"),
        "--precision": choice("auto", "fp32"),
        "--accept-truncated": SWITCH,
        "--force": SWITCH,
        "--init": file_opt("init", files(_read(shipped_model_path()))),
        "--config": file_opt("config", CONFIG),
    }
    data = files(_read(shared["dataset"]))
    return st.builds(
        lambda d, opt: case(
            ["train", "--data", PLACE + "data", "--out", "m.pt", "--epochs", "1", "--quiet"],
            {"data": d},
            opt,
        ),
        data,
        options(table),
    )


def _scripts() -> st.SearchStrategy[dict[str, Any]]:
    from toolstudio.commands.script import ACTIONS

    def step(name: str) -> st.SearchStrategy[dict[str, Any]]:
        spec = ACTIONS.get(name)
        keys = [*spec.required, *spec.optional] if spec else ["path"]
        return st.fixed_dictionaries(
            {"action": st.just(name)}, optional={k: VALUES | st.text(max_size=6) for k in keys}
        )

    steps = st.sampled_from([*ACTIONS, "optimise", "dance"]).flatmap(step)
    studio = st.fixed_dictionaries(
        {}, optional={"layout": st.just(str(LAYOUT)) | VALUES, "record": VALUES, "model": VALUES}
    )
    return st.fixed_dictionaries(
        {"step": st.lists(steps, max_size=3) | VALUES},
        optional={"studio": studio | VALUES, "extra": VALUES},
    )


def script(shared: dict[str, Path]) -> st.SearchStrategy[Case]:
    text = toml_file(
        _scripts(), f'[studio]\nlayout = "{LAYOUT}"\n[[step]]\naction = "optimize"\n'.encode()
    )
    table = {
        "--summary": val(st.sampled_from(["s.json", "../s.json", "", "/tmp"])),
        "--output-dir": val(st.sampled_from([".", "none", ""])),
        "--allow-failure": SWITCH,
    }
    return st.builds(
        lambda f, opt: case(
            ["script", PLACE + "script", "--recordings", "rec", "--no-record", "--quiet"],
            {"script": f},
            opt,
        ),
        text,
        options(table),
    )


def fit_world(shared: dict[str, Path]) -> st.SearchStrategy[Case]:
    stand_in = val(st.sampled_from(["slippery", "moon", ""])) | file_opt(
        "world", toml_file(worlds(), b"[object]\nmass = 0.05\n")
    )
    table = {
        "--probes": val(INT_ARGS),
        "--seed": val(INT_ARGS),
        "--name": val(st.text(max_size=6)),
        "--out": val(st.sampled_from(["w.toml", "", "."])),
    }
    return st.builds(
        lambda s, opt: case(
            ["fit-world", "--stand-in", *s[0], "--out", "w.toml", "--probes", "2"], s[1], opt
        ),
        stand_in,
        options(table),
    )


def export_dataset(shared: dict[str, Path]) -> st.SearchStrategy[Case]:
    fmt = st.sampled_from(["hdf5", "lerobot", "csv", ""])
    return st.builds(
        lambda d, f, force: Case(
            ["export-dataset", PLACE + "data", "--format", f, "--out", "x", *force], {"data": d}
        ),
        files(_read(shared["dataset"])),
        fmt,
        st.sampled_from([[], ["--force"]]),
    )


COMMANDS = {
    "optimize": optimize,
    "evaluate": evaluate,
    "execute": execute,
    "fabricate": fabricate,
    "collect": collect,
    "train": train,
    "script": script,
    "fit-world": fit_world,
    "export-dataset": export_dataset,
}


def slots_of(case_: Case) -> dict[str, str]:
    """File slot → how it is broken (the file's kind), for the known-bug filter."""
    out = {name: spec.kind for name, spec in case_.files.items()}
    for name, (_, inside) in case_.dirs.items():
        out |= {name: spec.kind for spec in inside.values()}  # noqa: B035 - one file per copy
    return out
