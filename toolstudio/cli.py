"""`toolstudio` command line: one sub-command per step of the data flow.

With no sub-command it opens the studio on the simulator with the shipped model. Each command
lives in `toolstudio/commands/<name>.py` with `add_arguments(parser)` and `run(args) -> int`; heavy
imports (torch, viser, rerun) happen inside `run`, so `--help` stays instant.

Conventions every command shares, kept here so no command has to remember them: bad input is
one line on stderr naming the problem and the fix, exit code 2, never a traceback (`UserError`,
and argparse's own errors reshaped to the same line); every `--help` shows the defaults; outputs
are checked writable before any work starts (`check_writable`); `--config FILE.toml` reads a
run's settings and `write_settings` records the effective ones beside its outputs, so
`--config that-file` replays the run.
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import sys
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

from toolstudio import __version__
from toolstudio.atomic import is_disk_full, no_space, write_text
from toolstudio.describe import record_command
from toolstudio.inputs import echo
from toolstudio.limits import Bound

if TYPE_CHECKING:
    from toolstudio.outlock import OutputLock

# name → help line; the module is toolstudio.commands.<name with - as _>.
COMMANDS: dict[str, str] = {
    "studio": "open the studio (viser app in a browser tab); the default",
    "collect": "collect a Tool-Net dataset with the paper's procedure (a)-(h)",
    "merge": "join the shards of one collection (`collect --shard I/N`) into one dataset",
    "train": "train Tool-Net on a dataset",
    "optimize": "optimize tool and/or trajectory for a layout's tasks",
    "fabricate": "turn an optimized tool image into a bendable wire, bend table and guide",
    "execute": "run an optimized (fabricated) tool and trajectory on the rig",
    "evaluate": "the paper's evaluation: optimized vs random tools, executed",
    "fit-world": "fit the simulator to a rig from a few executed pushes: a world file",
    "reproduce": "rerun the paper's experiments on the shipped layouts",
    "script": "run a sequence of studio actions headless from a TOML file",
    "view": "open a run's Rerun recording (native viewer, or the web viewer without a display)",
    "export-dataset": "export a dataset as LeRobot v3 (parquet) or HDF5",
    "hub": "push or pull a model or dataset (Hugging Face Hub or a folder hub)",
    "calibrate": "calibrate the real camera (workspace crop and colour thresholds)",
}
# Other spellings a command answers to (scripts already accept "optimise").
ALIASES: dict[str, list[str]] = {"optimize": ["optimise"]}
SETTINGS_FILE = "settings.toml"  # the effective settings of a run, beside its outputs


class UserError(Exception):
    """Bad input: printed as one clear message, exit code 2, no traceback."""


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Descriptions keep their example lines; every option with a real default shows it.

    Defaults that say nothing (None, False of a switch) are left out, so a flag's help is not
    padded with "(default: None)".
    """

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "%(default)" in text or _says_nothing(action.default):
            return text
        positional = not action.option_strings
        if positional and action.nargs not in (argparse.OPTIONAL, argparse.ZERO_OR_MORE):
            return text
        return f"{text} (default: %(default)s)".lstrip()


def _says_nothing(default: Any) -> bool:
    """None, a switch's False and SUPPRESS (by identity: a default of 0 is worth showing)."""
    return default is None or default is False or default is argparse.SUPPRESS


class Parser(argparse.ArgumentParser):
    """argparse's errors as the project's one line (exit 2), pointing at `--help`."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}; see `{self.prog} --help`\n")


def _module(name: str):
    return importlib.import_module(f"toolstudio.commands.{name.replace('-', '_')}")


def _show_defaults(parser: argparse.ArgumentParser) -> None:
    """Options without help text still show their default (the formatter needs some help)."""
    parser.formatter_class = HelpFormatter  # a command may have set its own in add_arguments
    for action in parser._actions:
        if action.help is None and not _says_nothing(action.default):
            action.help = "default: %(default)s"


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="toolstudio",
        description="A robot designs its own bent-wire tool (Tool-Net, IROS 2020).",
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"toolstudio {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    for name, help_text in COMMANDS.items():
        try:
            module = _module(name)
        except ModuleNotFoundError as exc:
            if exc.name != f"toolstudio.commands.{name}":
                raise
            continue
        p = sub.add_parser(
            name,
            aliases=ALIASES.get(name, []),
            help=help_text,
            description=(module.__doc__ or help_text).strip(),
            formatter_class=HelpFormatter,
        )
        module.add_arguments(p)
        _show_defaults(p)
        p.set_defaults(_run=module.run, _parser=p)
    return parser


def _has_command(parser: argparse.ArgumentParser, name: str) -> bool:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return name in action.choices
    return False


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser()
    bare = not argv or (argv[0].startswith("-") and argv[0] not in ("-h", "--help", "--version"))
    if bare and _has_command(parser, "studio"):
        argv = ["studio", *argv]
    args = parser.parse_args(argv)
    record_command(argv)  # README.md of every output says the command that made it
    if not getattr(args, "_run", None):
        parser.print_help()
        return 0
    try:
        if getattr(args, "config", None) is not None:
            args = apply_config(args._parser, args, argv[1:])
        return int(args._run(args) or 0)
    except UserError as exc:
        print(f"toolstudio {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a full disk anywhere in a run: one line, like bad input
        if not is_disk_full(exc):
            raise
        print(f"toolstudio {args.command}: error: {write_error(exc, args)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"toolstudio {args.command}: interrupted", file=sys.stderr)
        return 130


# -- outputs ---------------------------------------------------------------------------------------
def check_writable(path: str | Path, flag: str, *, folder: bool = False) -> Path:
    """Refuse an output that cannot be written, before any work starts; returns the path.

    A run that fails at its first write loses everything before it (for training, a whole
    epoch). The probe creates and removes a temporary file in the nearest folder
    that exists, which also catches read-only mounts and the permissions `os.access` misreports
    for root. Nothing is created when the check fails.
    """
    path = Path(path)
    if folder and path.exists() and not path.is_dir():
        raise UserError(f"{flag} {path} is a file; give a folder (it is created if missing)")
    if not folder and path.is_dir():
        raise UserError(f"{flag} {path} is a folder; give a file name inside it")
    probe = path if folder else path.parent
    while not probe.exists() and not probe.is_symlink():
        probe = probe.parent
    if not probe.is_dir():
        raise UserError(f"{flag} {path}: {probe} is a file, not a folder; choose another place")
    try:
        fd, name = tempfile.mkstemp(dir=probe, prefix=".toolstudio-probe-")
        os.close(fd)
        os.unlink(name)
    except OSError as exc:
        raise UserError(
            f"{flag} {path}: cannot write in {probe} ({exc.strerror}); choose a writable place"
        ) from None
    if not folder and path.exists() and not os.access(path, os.W_OK):
        raise UserError(f"{flag} {path} is read-only; choose another file or make it writable")
    return path


def writing(path: str | Path, flag: str) -> OutputLock:
    """The lock of an output (`outlock.hold`), taken before any work and held by `with` until
    the command is done; another live writer of it is one line (`UserError`) naming it."""
    from toolstudio.outlock import OutputBusy, hold

    try:
        return hold(path)
    except OutputBusy as exc:
        raise UserError(exc.sentence(flag)) from None
    except OSError as exc:  # its folder cannot take the lock file
        raise UserError(f"{flag} {path}: {exc.strerror or exc}; choose another place") from None


_OUTPUT_FLAGS = ("out", "rrd", "preview", "summary", "output_dir")


def write_error(
    exc: OSError, args: argparse.Namespace | None = None, path: Any = None
) -> UserError:
    """A failed write as one line: a full disk (ENOSPC, EDQUOT, EFBIG alike) says so, naming
    the file and the output option that chose its place; anything else names the file and why."""
    if path is None:  # a failed write() names no file: the run's --out is the best guess
        path = exc.filename or getattr(args, "out", None) or "the output"
    if not is_disk_full(exc):
        return UserError(f"cannot write {path}: {exc.strerror or exc}")
    return UserError(no_space(path, _flag_for(args, Path(str(path)))))


def _flag_for(args: argparse.Namespace | None, path: Path) -> str:
    """The output option whose file or folder holds `path` (`--out` when none does)."""
    for name in _OUTPUT_FLAGS:
        value = getattr(args, name, None)
        if isinstance(value, str | Path):
            given = Path(value).absolute()
            if path.absolute() == given or path.absolute().is_relative_to(given):
                return f"--{name.replace('_', '-')}"
    return "--out"


def world_option(name: str | None, rig: Any) -> Any:
    """`--world NAME|FILE` loaded against the rig it changes (None: none given); a bad world is
    one line (`UserError`), before any work."""
    if name is None:
        return None
    from toolstudio.world import WorldError, load_world

    try:
        return load_world(name, rig)
    except WorldError as exc:
        raise UserError(str(exc)) from exc


WORLD_HELP = (
    "execute in a world the model never saw: a shipped one (slippery, sticky, heavy, "
    "big-object, small-light, sloppy-arm, hand-bent, square-object, camera-offset, worn-gears) "
    "or a world file (docs/worlds.md)"
)


def check_range(
    flag: str, value: float | None, low: float | None = None, high: float | None = None
) -> None:
    """A numeric option inside [low, high] and finite; None means "not given" and passes."""
    if value is None:
        return
    inside = math.isfinite(value) and (low is None or value >= low)
    if inside and (high is None or value <= high):
        return
    bounds = " and ".join([f"≥ {low}"] * (low is not None) + [f"≤ {high}"] * (high is not None))
    raise UserError(f"{flag} must be a finite number {bounds}, got {value}")


class Number:
    """An argparse `type=`: a whole or finite number inside a `Bound`, for every command alike.

    argparse puts the flag in front ("argument --seed: must be ..."), so a refusal always names
    the flag and the range, and a `--config` file's value goes through the same check.
    """

    def __init__(self, bound: Bound) -> None:
        self.bound = bound
        self.kind: type = int if bound.whole else float
        self.__name__ = "whole number" if bound.whole else "number"

    def __call__(self, text: str | int | float) -> int | float:
        try:
            value = self.kind(text)
        except (TypeError, ValueError, OverflowError):
            raise argparse.ArgumentTypeError(f"{echo(text)} is not a {self.__name__}") from None
        problem = self.bound.problem(value)
        if problem:
            raise argparse.ArgumentTypeError(problem)
        return value


def number(
    bound: Bound | None = None, *, low: float | None = None, high: float | None = None
) -> Number:
    """`Number` of a shared bound (`toolstudio.limits`), or of a whole-number range given here."""
    return Number(bound or Bound(low, high))


def finite(low: float | None = None, high: float | None = None) -> Number:
    """A finite float (NaN and ±inf refused) inside [low, high]."""
    return Number(Bound(low, high, whole=False))


# -- run settings (--config FILE.toml) ---------------------------------------------------------
def add_config_argument(parser: argparse.ArgumentParser) -> None:
    """`--config FILE.toml`: settings of an earlier run (its settings.toml), flags override it."""
    parser.add_argument(
        "--config",
        type=Path,
        metavar="FILE.toml",
        help=f"read the settings from a TOML file (a run's {SETTINGS_FILE}); flags given on "
        "the command line win",
    )


def _settable(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    skip = {"help", "config", "_run", "_parser"}
    return {
        a.dest: a
        for a in parser._actions
        if a.dest not in skip and not isinstance(a, argparse._HelpAction)
    }


def apply_config(
    parser: argparse.ArgumentParser, args: argparse.Namespace, argv: list[str]
) -> argparse.Namespace:
    """args with the file's settings filled in wherever the command line did not set them.

    Each value goes through the option's own type and choices, so a file is checked exactly as
    the flags are; unknown keys are refused (a typo must not be silently ignored).
    """
    path = Path(args.config)
    data = read_toml(path, "--config")
    actions = _settable(parser)
    unknown = sorted(set(data) - set(actions))
    if unknown:
        raise UserError(
            f"--config {path}: unknown setting(s) {', '.join(unknown)}; "
            f"known: {', '.join(sorted(actions))}"
        )
    given = _given(parser, argv)
    for key, value in data.items():
        if key in given:
            continue
        setattr(args, key, _convert(actions[key], value, path))
    return args


def _given(parser: argparse.ArgumentParser, argv: list[str]) -> set[str]:
    """The options the command line set itself (abbreviated, `--x=1` or positional alike)."""
    saved = [(a, a.default) for a in parser._actions]
    try:
        for action, _ in saved:
            action.default = argparse.SUPPRESS
        return set(vars(parser.parse_args(argv)))
    finally:
        for action, default in saved:
            action.default = default


def _convert(action: argparse.Action, value: Any, path: Path) -> Any:
    where = f"--config {path}: {action.dest}"
    if isinstance(action, argparse._StoreTrueAction | argparse._StoreFalseAction):
        if not isinstance(value, bool):
            raise UserError(f"{where} must be true or false, got {echo(value)}")
        return value
    if value is None:
        return None
    if action.nargs in ("+", "*") and not isinstance(value, dict):  # several values: a list
        items = value if isinstance(value, list) else [value]
        if action.nargs == "+" and not items:
            raise UserError(f"{where}: give at least one value")
        kind = action.type if callable(action.type) else None
        single = argparse.Action(action.option_strings, action.dest, type=kind)
        single.choices = action.choices
        return [_convert(single, v, path) for v in items]
    convert = action.type
    if callable(convert) and not isinstance(value, bool):
        base = getattr(convert, "kind", convert)
        try:
            if base in (int, float) and isinstance(value, str):
                raise ValueError
            if base is int and isinstance(value, float) and not value.is_integer():
                raise ValueError
            value = convert(value)
        except argparse.ArgumentTypeError as exc:
            raise UserError(f"{where} {exc}") from None
        except (TypeError, ValueError, OverflowError):
            name = getattr(convert, "__name__", "value")
            raise UserError(f"{where}: {echo(value)} is not a valid {name}") from None
    elif isinstance(value, bool | dict | list):
        raise UserError(f"{where}: expected a single value, got {echo(value)}")
    else:
        value = str(value) if action.type is None and not isinstance(value, int | float) else value
    if action.choices is not None and value not in action.choices:
        raise UserError(
            f"{where}: {echo(value)} is not one of {', '.join(map(str, action.choices))}"
        )
    return value


def write_settings(args: argparse.Namespace, path: str | Path, *, exclude: tuple = ()) -> Path:
    """Record the run's effective settings as TOML, so `--config PATH` replays the run."""
    return write_text(path, settings_text(args, Path(path).name, exclude=exclude))


def settings_text(args: argparse.Namespace, name: str, *, exclude: tuple = ()) -> str:
    """The TOML `write_settings` writes, for a command that writes its outputs itself (a result
    directory is written whole, so its settings file goes in with the rest)."""
    skip = {"command", "config", "_run", "_parser", *exclude}
    lines = [f"# toolstudio {args.command} {__version__}: replay with --config {name}"]
    for key, value in sorted(vars(args).items()):
        if key not in skip and value is not None:
            lines.append(f"{key} = {_toml_value(value)}")
    return "\n".join(lines) + "\n"


def _toml_value(value: Any) -> str:
    """A flat TOML value (settings are scalars); JSON's string escapes are valid TOML."""
    import json

    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return (
            repr(value)
            if math.isfinite(value)
            else ("nan" if value != value else ("inf" if value > 0 else "-inf"))
        )
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return json.dumps(str(value))


def read_toml(path: str | Path, what: str) -> dict[str, Any]:
    """A TOML file as a dict, or one `UserError` line for a missing, unreadable or invalid one."""
    from toolstudio.config import ConfigError, load_toml

    try:
        return load_toml(path, what)
    except ConfigError as exc:
        raise UserError(str(exc)) from None


if __name__ == "__main__":  # `python -m toolstudio.cli` (torchrun): one module, one UserError
    from toolstudio.cli import main as _main

    raise SystemExit(_main())
