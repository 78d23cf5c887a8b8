"""Reading a user's input file safely: one place for the checks every reader needs.

Layouts, worlds, rig configs, scripts, run settings, tool files and result JSON are all named by
a user, and a path can be anything: `/dev/zero` (a read that never ends), a FIFO with no writer
(an open that never returns), a 10 GB log given by mistake, or TOML/JSON nested ten thousand
deep (a RecursionError inside the parser). Every reader goes through `read_input_text` (or
`check_input_file` for the large binary files: datasets, models), so each of these is one
refusal naming the file and what it is, before anything blocks or fills memory.

`echo` shortens a value quoted back in a message: a 200,000-element list in a layout must not
become a megabyte-long error line.
"""

from __future__ import annotations

import json
import os
import stat
import tomllib
from pathlib import Path
from typing import Any

MAX_INPUT_BYTES = 16 * 1024 * 1024  # text inputs (TOML, JSON); the largest real one is < 1 MB
MAX_ECHO_CHARS = 80  # a value quoted back in an error message


class InputError(ValueError):
    """An input file that cannot be read as given; the message names the file and the fix."""


def _kind(mode: int) -> str:
    """What a non-regular file is, in words a user recognises."""
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def check_input_file(
    path: str | Path, what: str, error: type[Exception] = InputError, fix: str = "give a file"
) -> Path:
    """`path` if it is an existing regular file (symlinks followed), else one `error`.

    Uses `stat`, never `open`: opening a FIFO for reading blocks until a writer comes, and a
    device reads forever, so neither may be opened at all.
    """
    path = Path(path)
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        raise error(f"{what} {path} does not exist; {fix}") from None
    except OSError as exc:
        raise error(f"{what} {path} cannot be read ({exc.strerror}); check the path") from None
    if not stat.S_ISREG(mode):
        raise error(f"{what} {path} is {_kind(mode)}, not a regular file; {fix}")
    return path


def read_input_bytes(
    path: str | Path,
    what: str,
    error: type[Exception] = InputError,
    fix: str = "give a file",
    limit: int = MAX_INPUT_BYTES,
) -> bytes:
    """The bytes of a regular file of at most `limit` bytes, else one `error`.

    Reads at most `limit + 1` bytes (a file that grows while read is still capped) from a
    descriptor opened non-blocking and checked again with `fstat`, so a file swapped for a
    FIFO between the check and the open cannot hang the read either.
    """
    path = check_input_file(path, what, error, fix)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError as exc:
        raise error(
            f"{what} {path} cannot be read ({exc.strerror}); check its permissions"
        ) from None
    with os.fdopen(fd, "rb") as f:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise error(f"{what} {path} is {_kind(info.st_mode)}, not a regular file; {fix}")
        if info.st_size > limit:
            raise _too_large(path, what, error, fix, limit)
        try:
            data = f.read(limit + 1)
        except OSError as exc:
            raise error(f"{what} {path} cannot be read ({exc.strerror}); {fix}") from None
    if len(data) > limit:
        raise _too_large(path, what, error, fix, limit)
    return data


def _too_large(path: Path, what: str, error: type[Exception], fix: str, limit: int) -> Exception:
    return error(
        f"{what} {path} is larger than {limit / 2**20:g} MiB, too large for a {what}; {fix}"
    )


def read_input_text(
    path: str | Path,
    what: str,
    error: type[Exception] = InputError,
    fix: str = "give a text file",
    limit: int = MAX_INPUT_BYTES,
) -> str:
    """`read_input_bytes` decoded as UTF-8; a binary file is one `error`."""
    data = read_input_bytes(path, what, error, fix, limit)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        raise error(f"{what} {path} is not a text file (not UTF-8); {fix}") from None


def parse_toml(text: str, where: str, error: type[Exception] = InputError) -> dict[str, Any]:
    """TOML text as a dict; invalid or absurdly nested TOML is one `error`."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{where} is not valid TOML: {exc}; fix the line it names") from None
    except RecursionError:
        raise error(f"{where} is nested too deeply to be a toolstudio file; flatten it") from None


def parse_json(text: str, where: str, error: type[Exception] = InputError) -> Any:
    """JSON text as Python values; invalid or absurdly nested JSON is one `error`."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise error(f"{where} is not valid JSON ({exc}); fix or replace it") from None
    except RecursionError:
        raise error(f"{where} is nested too deeply to be a toolstudio file; replace it") from None


def load_json(
    path: str | Path, what: str, error: type[Exception] = InputError, fix: str = "give a JSON file"
) -> Any:
    """A JSON input file through every check above (regular file, size, UTF-8, nesting)."""
    return parse_json(read_input_text(path, what, error, fix), f"{what} {path}", error)


def echo(value: Any, limit: int = MAX_ECHO_CHARS) -> str:
    """`repr(value)` cut to `limit` characters (with the full length said) for an error line."""
    text = repr(value)
    if len(text) <= limit:
        return text
    return f"{text[: limit - 1]}… ({len(text)} characters)"
