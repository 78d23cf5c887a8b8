"""One writer per output, and nothing a killed writer left behind is lost or kept by mistake.

Without a lock, two runs into one `--out` both pass the check at their start, optimize for
minutes, then replace each other's result, and both say "wrote". So every writer of an output holds its
lock (`hold`) from before any work until the output is in place: `.NAME.lock` beside it, an
flock that the kernel drops however the process ends, holding who took it (pid, command, since
when) so the loser can say whom it waits for. A lock file left by a dead process blocks nothing:
its flock went with the process.

An output is replaced by exchanging it with its complete temporary sibling in one step
(`install`: renameat2 RENAME_EXCHANGE), or, where the file system cannot, by two renames. A
kill between those renames, or while a temporary sibling is filled or the old one removed,
leaves `.NAME.old-…` / `.NAME.tmp-…` siblings; whoever takes the lock next (a writer, or a
reader such as fabricate and execute through `recover`) is alone by construction, so they are
all a dead writer's: the old output is put back when the new one never arrived, removed when it
did, and every unfinished temporary is removed, each said in one line.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import fcntl
import functools
import json
import os
import re
import shlex
import shutil
import sys
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

Say = Callable[[str], None]
_RENAME_EXCHANGE = 2  # linux/fs.h
_AT_FDCWD = -100
_registry: dict[str, _Held] = {}  # the locks this process holds: path → count, so they nest
_registry_lock = threading.Lock()


class OutputBusy(ValueError):
    """Another live process holds the output's lock (the message names it and the fix)."""

    def __init__(self, output: Path | str, holder: str) -> None:
        self.output, self.holder = output, holder
        super().__init__(self.sentence())

    def sentence(self, flag: str | None = None) -> str:
        """The one line, naming the output by the flag that gave it (`--out DIR`)."""
        named = f"{flag} {self.output}" if flag else str(self.output)
        return (
            f"{named} is being written by {self.holder}; wait for it to finish or stop it, "
            f"or choose another {flag or 'output'}"
        )


def note(line: str) -> None:
    """The default `say`: one line on stderr, where the CLI's warnings go."""
    print(f"note: {line}", file=sys.stderr, flush=True)


def lock_path(output: Path) -> Path:
    return output.parent / f".{output.name}.lock"


def sibling(output: Path, kind: str) -> Path:
    """A new hidden directory `.NAME.<kind>-<hex>` beside `output` (mkdir, so the umask applies
    as for any output: tempfile.mkdtemp would leave the renamed result readable by its owner
    only). `recover` knows these names."""
    for _ in range(100):
        path = output.parent / f".{output.name}.{kind}-{uuid.uuid4().hex[:8]}"
        try:
            path.mkdir()
        except FileExistsError:
            continue
        return path
    raise OSError(f"cannot create a temporary directory beside {output}")


@dataclass
class _Held:
    fd: int
    path: Path  # the lock file
    count: int
    made: list[Path]  # parent folders this lock created, removed on release when still empty


def _absolute(output: str | Path) -> Path:
    path = Path(os.path.abspath(output))
    if not path.name:
        raise OSError(errno.EINVAL, "the root of the file system cannot be an output", output)
    return path


def _command() -> str:
    """This process's command line as a person typed it (`python -c`'s `-c` left out)."""
    argv = sys.argv or ["?"]
    head = Path(argv[0]).name
    words = argv[1:] if head in ("-c", "-m", "") else [head, *argv[1:]]
    text = shlex.join(words) if words else "?"
    return text if len(text) <= 200 else text[:197] + "..."


def _holder(path: Path) -> str:
    """Who holds the lock file at `path`, in words, from what it wrote there."""
    try:
        info = json.loads(path.read_text())
        pid = int(info["pid"])
        who = f"pid {pid} ({info['command']}) since {info['since']}"
    except (OSError, ValueError, KeyError, TypeError):
        return "another process (it is starting)"
    try:
        os.kill(pid, 0)
    except ProcessLookupError:  # its lock lives on in a child it forked
        return f"{who}, which has ended; a process it started still holds the lock"
    except OSError:
        pass  # alive, another user's
    return who


def _make_parents(directory: Path) -> list[Path]:
    """mkdir -p, returning the folders it created (deepest last)."""
    missing = [p for p in (directory, *directory.parents) if not p.exists()][::-1]
    for p in missing:
        p.mkdir(exist_ok=True)
    return missing


def _open_locked(path: Path, output: Path) -> int:
    """An fd of the lock file at `path`, flocked; OutputBusy when a live process has it.

    The file is unlinked by its holder on release; an fd opened before that locks a file no
    longer at `path`, so the inode is compared after locking and the open retried."""
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise OutputBusy(output, _holder(path)) from None
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            return fd
        os.close(fd)


def _acquire(output: Path, parents: bool, say: Say) -> str:
    key = os.path.join(os.path.realpath(output.parent), output.name)  # one per file, however named
    with _registry_lock:
        held = _registry.get(key)
        if held is not None:
            held.count += 1
            return key
        made = _make_parents(output.parent) if parents else []
        path = lock_path(output)
        try:
            fd = _open_locked(path, output)
        except BaseException:
            _remove_empty(made)
            raise
        stamp = {"pid": os.getpid(), "command": _command(), "since": time.strftime("%F %T")}
        try:
            os.ftruncate(fd, 0)
            os.write(fd, json.dumps(stamp).encode())
        except OSError:  # a full disk: the lock holds without its note, the real write says why
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)
        _registry[key] = _Held(fd, path, 1, made)
    try:
        recover_locked(output, say)
    except BaseException:
        _release(key)
        raise
    return key


def _release(key: str) -> None:
    with _registry_lock:
        held = _registry[key]
        held.count -= 1
        if held.count:
            return
        del _registry[key]
        try:
            held.path.unlink(missing_ok=True)  # while locked: a waiter retries on a new file
        finally:
            os.close(held.fd)
        _remove_empty(held.made)


def _remove_empty(folders: list[Path]) -> None:
    for p in reversed(folders):
        try:
            p.rmdir()
        except OSError:
            return


class OutputLock:
    """A held lock of one output (`hold`), released by `with`'s end or `release()`."""

    def __init__(self, output: str | Path, *, parents: bool = True, say: Say = note) -> None:
        self.output = _absolute(output)
        self._key: str | None = _acquire(self.output, parents, say)

    def release(self) -> None:
        if self._key is not None:
            key, self._key = self._key, None
            _release(key)

    def __enter__(self) -> OutputLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def hold(output: str | Path, *, parents: bool = True, say: Say = note) -> OutputLock:
    """The lock of `output`, taken now: OutputBusy when another live process has it; nested
    holds in one process share it. Taking it first recovers what a killed writer left.

    parents: create missing parent folders for the lock file (removed again on release when
    nothing else went into them).
    """
    return OutputLock(output, parents=parents, say=say)


def recover(output: str | Path, say: Say = note) -> None:
    """For a reader: recover what a killed writer left beside `output`, if no live writer holds
    it (a live one finishes its own replacement) and its folder can take the lock file."""
    try:
        with hold(output, parents=False, say=say):
            pass
    except (OutputBusy, OSError):
        return


def _leftovers(output: Path) -> tuple[list[Path], list[Path]]:
    """The `.NAME.old-…` and the unfinished `.NAME.tmp-…` / `.NAME.stage-…` siblings of
    `output` (`atomic.staged_files` writes a stage), newest first."""
    pattern = re.compile(rf"\.{re.escape(output.name)}\.(old|tmp|stage)-[0-9a-f]+")
    found: dict[str, list[Path]] = {"old": [], "tmp": []}
    try:
        entries = list(output.parent.iterdir())
    except OSError:
        return [], []
    for p in entries:
        m = pattern.fullmatch(p.name)
        if m:
            found["old" if m.group(1) == "old" else "tmp"].append(p)

    def newest(p: Path) -> float:
        return -p.lstat().st_mtime

    return sorted(found["old"], key=newest), sorted(found["tmp"], key=newest)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def recover_locked(output: Path, say: Say = note) -> None:
    """Put back or remove what killed writers left beside `output`; the caller holds its lock,
    so no live writer owns any of it."""
    olds, tmps = _leftovers(output)
    for old in olds:
        inside = old / output.name
        if not inside.exists():
            say(f"removed {old.name}, an empty leftover of a killed run beside {output}")
        elif not output.exists():
            os.replace(inside, output)
            say(f"restored {output} from {old.name}: a run was killed while replacing it")
        else:
            say(f"removed {old.name}: the previous {output}, which a killed run had replaced")
        _remove(old)
    for tmp in tmps:
        _remove(tmp)
        say(f"removed {tmp.name}, the unfinished output of a killed run beside {output}")


@functools.cache
def _renameat2() -> Callable[..., int] | None:
    try:
        return ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return None


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one step (Linux renameat2); False where the system cannot."""
    renameat2 = _renameat2()
    if renameat2 is None:
        return False
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP):
        return False
    raise OSError(code, os.strerror(code), str(b))


def install(tmp: Path, output: Path) -> None:
    """Put the complete `tmp` at `output`; an existing output is kept until then and removed
    after. On an error the old output is where it was and `tmp` is the caller's to remove."""
    if not output.exists():
        os.replace(tmp, output)
        return
    if _exchange(tmp, output):
        _remove(tmp)  # now the old output
        return
    old = sibling(output, "old")
    try:
        os.replace(output, old / output.name)
        try:
            os.replace(tmp, output)
        except BaseException:
            os.replace(old / output.name, output)
            raise
    finally:
        _remove(old)
