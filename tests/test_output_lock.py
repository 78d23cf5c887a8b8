"""One writer per output directory, and what a killed writer leaves is put back or removed.

Real processes where it matters: the first `optimize` is a subprocess holding --out while it
optimises (flock is per process), the second is refused at once naming it; the first is then
SIGKILLed, and its lock file, left behind, must not block the next run. What a SIGKILL between
the two renames of `--force` leaves is made by hand, exactly as such a kill leaves it.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from toolstudio import outlock
from toolstudio.cli import main
from toolstudio.results import write_directory

ROOT = Path(__file__).resolve().parents[1]
LATERAL = ROOT / "layouts" / "push-lateral.toml"
SMALL = ["--batch", "4", "--iters", "3", "--seed", "1", "--rounds", "1", "--device", "cpu"]


def cli(*args: object) -> int:
    return main([str(a) for a in args])


def optimize(out: Path, *extra: str) -> int:
    return cli("optimize", LATERAL, *SMALL, "--quiet", "--out", out, *extra)


def files(directory: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(directory)): p.read_bytes()
        for p in sorted(directory.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def made(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One real result of the small run, copied by each test that needs a result."""
    out = tmp_path_factory.mktemp("made") / "out"
    assert optimize(out) == 0
    return out


def test_a_second_run_into_the_same_out_is_refused_at_once_naming_the_first(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    entry = "import sys; from toolstudio.cli import main; sys.exit(main())"
    slow = [*SMALL, "--iters", "100000", "--verify", "1"]  # later flags win
    first = subprocess.Popen(
        [sys.executable, "-c", entry, "optimize", str(LATERAL), *slow, "--quiet", "--out", out],
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert first.stderr is not None
        seen: list[str] = []
        while not seen or "Ctrl-C keeps the best so far" not in seen[-1]:  # it is optimising
            seen.append(first.stderr.readline())
            assert seen[-1], f"the first run ended before optimising: {seen}"
        orphan = tmp_path / ".out.tmp-0123abcd"  # as if it were the live run's temporary
        orphan.mkdir()
        capsys.readouterr()
        assert optimize(out) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1, err  # one line, before any work ("optimizing ..." never printed)
        assert f"--out {out} is being written by pid {first.pid} (optimize " in err[0]
        assert "--iters 100000" in err[0] and "since" in err[0] and "another --out" in err[0]
        assert orphan.is_dir() and not out.exists()  # a live holder's siblings are its own
    finally:
        first.kill()  # SIGKILL: no handler, no cleanup; the kernel drops its flock
        first.wait()
    assert (tmp_path / ".out.lock").exists()  # a dead pid's lock file ...
    assert optimize(out) == 0  # ... blocks nothing
    assert "removed .out.tmp-0123abcd, the unfinished output of a killed run" in (
        capsys.readouterr().err
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # lock released, orphan gone


def _killed_between_the_renames(out: Path) -> Path:
    """What `optimize --force` killed between its renames leaves: the old result moved aside
    into `.out.old-…/out`, no `out`, the new one in a `.out.tmp-…` sibling."""
    old = out.parent / ".out.old-1a2b3c4d"
    old.mkdir()
    os.replace(out, old / out.name)
    new = out.parent / ".out.tmp-5e6f7a8b"
    new.mkdir()
    (new / "tool.png").write_bytes(b"never finished")
    return old


@pytest.mark.parametrize("then", ["optimize", "execute"])
def test_a_force_killed_between_its_renames_is_restored_by_the_next_command(
    made: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], then: str
) -> None:
    out = tmp_path / "out"
    shutil.copytree(made, out)
    before = files(out)
    old = _killed_between_the_renames(out)
    capsys.readouterr()
    if then == "optimize":  # restored, so it is an existing result again: --force to replace
        assert optimize(out, "--seed", "2") == 2
    else:  # a reader finds the result where it was
        assert cli("execute", out, "--trials", "1", "--allow-failure") == 0
    err = capsys.readouterr().err
    assert f"restored {out} from {old.name}: a run was killed while replacing it" in err
    assert "removed .out.tmp-5e6f7a8b" in err
    # execute adds its record, and the README names it (describe.write_result_readme)
    added = ("execution.json", "README.md") if then == "execute" else ()
    after = {k: v for k, v in files(out).items() if k not in added}
    before = {k: v for k, v in before.items() if k not in added}
    assert after == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_the_old_result_a_completed_replacement_left_is_removed_by_a_reader(
    made: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Killed after the new result was in place, before the old one was removed."""
    out = tmp_path / "out"
    shutil.copytree(made, out)
    shutil.copytree(made, tmp_path / ".out.old-1a2b3c4d" / "out")
    before = files(out)
    capsys.readouterr()
    assert (
        cli("execute", out, "--trials", "1", "--allow-failure", "--out", tmp_path / "x.json") == 0
    )
    err = capsys.readouterr().err
    assert "removed .out.old-1a2b3c4d: the previous" in err
    assert files(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "x.json"]


@pytest.mark.parametrize("where", ["absolute", "relative"])
def test_a_script_experience_file_outside_the_output_dir_is_refused_before_anything(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, where: str
) -> None:
    inside = tmp_path / "inside"
    inside.mkdir()
    monkeypatch.chdir(inside)
    path = tmp_path / "elsewhere" / "deep" / "exp.jsonl" if where == "absolute" else "../e.jsonl"
    script = tmp_path / "s.toml"
    script.write_text(
        f'[studio]\nlayout = "{LATERAL}"\n\n[[step]]\naction = "settings"\n'
        f'batch = 4\niterations = 1\nrounds = 1\nexperience = "{path}"\n\n'
        '[[step]]\naction = "optimize"\n'
    )
    assert cli("script", script, "--no-record", "--recordings", "rec", "--quiet") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "step 1 (settings) experience" in err[0], err
    assert "outside the output folder" in err[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["inside", "s.toml"]
    assert list(inside.iterdir()) == []  # not even the run's recordings folder


def _write(text: str):
    return lambda d: (d / "result.json").write_text(text)


def test_force_replaces_a_result_in_one_step_where_the_file_system_can(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """No moment without the result: a reader (or a kill) between two renames once found none."""
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    if not outlock._exchange(a, b):
        pytest.skip("this file system cannot exchange two directories (renameat2)")
    out = tmp_path / "out"
    write_directory(out, _write("1"))
    present: list[bool] = []
    rename = os.replace

    def watched(src: object, dst: object) -> None:
        rename(src, dst)  # type: ignore[arg-type]
        present.append(out.is_dir())

    monkeypatch.setattr(os, "replace", watched)
    write_directory(out, _write("2"), force=True)
    assert (out / "result.json").read_text() == "2" and all(present), present
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b", "out"]


def test_without_the_exchange_force_still_replaces_whole(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(outlock, "_exchange", lambda a, b: False)
    out = tmp_path / "out"
    write_directory(out, _write("1"))
    write_directory(out, _write("2"), force=True)
    assert (out / "result.json").read_text() == "2"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
