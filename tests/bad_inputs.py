"""The catalogue of bad command-line inputs: every one must end in one clear line and exit 2.

Each entry builds its bad files in a fresh folder (`Place`) and returns the argv; `mentions` is
what the one line must name (the flag, the key or the file) so a message that says nothing
useful fails. `tests/test_bad_inputs.py` runs every entry through the real CLI entry point and
checks exit code 2, exactly one line on stderr, no traceback, and that no file was created,
changed or removed. The figures in docs/reliability.md count this list.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import stat
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from toolstudio.config import DEFAULT_RIG
from toolstudio.data.collect import CollectConfig
from toolstudio.geometry import mount_pixel
from toolstudio.inputs import MAX_INPUT_BYTES

REPO = Path(__file__).resolve().parent.parent
LAYOUT = REPO / "layouts" / "push-lateral.toml"
TASK = '[[task]]\nname = "a"\nstart = [0.10, 0.40]\ntarget = [0.00, 0.28]\n'
SIZE = DEFAULT_RIG.tool.image_size


TINY = CollectConfig(C_changed=1, C_unchanged=1, C_seq=2, max_attempts=60)


def build_shared(root: Path) -> dict[str, Path]:
    """The good artefacts the bad inputs break: a small dataset collected on the pymunk rig, the
    same cut off mid-collection, a result directory as `optimize` writes it."""
    from fabricate_fixtures import KNOWN, write_result

    from toolstudio.data.session import collect_dataset
    from toolstudio.wire import Wire, rasterize

    dataset = root / "small.tsd"
    collect_dataset(dataset, tools=3, seed=1, cfg=TINY, workers=1, progress=False)
    truncated = root / "truncated.tsd"
    shutil.copy(dataset, truncated)
    with truncated.open("r+b") as f:  # a collection stopped during the third tool
        f.truncate(int(dataset.stat().st_size * 0.9))
    wire = Wire(KNOWN["L"][0])
    result = write_result(
        root / "result",
        [0.1, 0.4],
        [0.0, 0.28],
        [0.1, 0.2],
        [0.3, 0.1],
        rasterize(wire, DEFAULT_RIG),
    )
    return {"root": root, "dataset": dataset, "truncated": truncated, "result": result}


def snapshot(*roots: Path) -> dict[str, tuple[bytes, int] | None]:
    """Every file under `roots` (content and mode) and folder (None): equal before and after a
    refused input, or the refusal touched something."""
    files: dict[str, tuple[bytes, int] | None] = {}
    for root in roots:
        for path in sorted(root.rglob("*")):
            files[str(path)] = (path.read_bytes(), path.stat().st_mode) if path.is_file() else None
    return files


def run_cli(argv: list[str]) -> int | str | None:
    """`main` as the console script runs it: argparse's errors leave through SystemExit(2)."""
    from toolstudio.cli import main

    try:
        return main(argv)
    except SystemExit as exc:
        return exc.code


@dataclass
class Place:
    """A scratch folder with the shared good artefacts (a dataset, a result, a model) at hand."""

    dir: Path
    dataset: Path  # a complete small dataset
    truncated: Path  # the same, cut off mid-collection
    result: Path  # a result directory of `optimize` (read-only use: copy it to break it)
    model: Path

    def file(self, name: str, content: str | bytes) -> str:
        path = self.dir / name
        path.parent.mkdir(parents=True, exist_ok=True)
        (path.write_bytes if isinstance(content, bytes) else path.write_text)(content)
        return str(path)

    def folder(self, name: str) -> str:
        (self.dir / name).mkdir(parents=True, exist_ok=True)
        return str(self.dir / name)

    def readonly(self, name: str) -> str:
        """A path in a folder nobody may write to (root ignores mode bits: /sys refuses it)."""
        if os.geteuid() == 0:
            return f"/sys/toolstudio-readonly/{name}"
        folder = self.dir / "readonly"
        folder.mkdir(exist_ok=True)
        folder.chmod(stat.S_IRUSR | stat.S_IXUSR)
        return str(folder / name)

    def result_copy(self, edit: Callable[[dict], None] | None = None) -> str:
        """A copy of the good result with `edit` applied to its result.json."""
        out = self.dir / "result"
        shutil.copytree(self.result, out)
        if edit is not None:
            doc = json.loads((out / "result.json").read_text())
            edit(doc)
            (out / "result.json").write_text(json.dumps(doc))
        return str(out)

    def png(self, name: str, image: np.ndarray) -> str:
        path = self.dir / name
        assert cv2.imwrite(str(path), image)
        return str(path)

    def layout(self, text: str) -> str:
        return self.file("bad.toml", text)

    def fifo(self, name: str) -> str:
        """A named pipe nobody writes to: opening it for reading would block for ever."""
        path = self.dir / name
        os.mkfifo(path)
        return str(path)

    def sparse(self, name: str, size: int) -> str:
        """A file of `size` zero bytes that takes no disk space."""
        path = self.dir / name
        with path.open("wb") as f:
            f.truncate(size)
        return str(path)


@dataclass(frozen=True)
class BadInput:
    id: str
    argv: Callable[[Place], list[str]]
    mentions: str  # the one line must contain this (case-sensitive)
    absent: str | None = None  # ... and must not contain this


def _optimize(p: Place, layout: str, *extra: str) -> list[str]:
    out = str(p.dir / "run")
    quick = ["--iters", "1", "--batch", "2", "--verify", "0", "--rounds", "1", "--device", "cpu"]
    return ["optimize", layout, "--out", out, *quick, *extra]


def _train(p: Place, *extra: str, data: str | None = None, out: str | None = None) -> list[str]:
    data = data or str(p.dataset)
    out = out or str(p.dir / "model.pt")
    return ["train", "--data", data, "--out", out, "--epochs", "1", "--quiet", *extra]


def _collect(p: Place, *extra: str, out: str | None = None) -> list[str]:
    out = out or str(p.dir / "new.tsd")
    return ["collect", "--out", out, "--tools", "1", "--workers", "1", "--no-progress", *extra]


def _tool_png(p: Place, image: np.ndarray) -> list[str]:
    tool = p.png("tool.png", image)
    return _optimize(p, str(LAYOUT), "--mode", "trajectory", "--tool", tool)


def _no_stroke_from_mount() -> np.ndarray:
    img = np.zeros((SIZE, SIZE), np.uint8)
    img[4:12, 4:30] = 255  # a bar far from the mount
    row, col = mount_pixel(DEFAULT_RIG)
    assert img[max(row - 4, 0) :, max(col - 4, 0) : col + 5].sum() == 0
    return img


def _solid_rgb() -> np.ndarray:
    img = np.zeros((SIZE, SIZE, 3), np.uint8)
    img[:] = (200, 40, 10)  # BGR: a solid blue
    return img


def _script(p: Place, steps: str, *extra: str) -> list[str]:
    script = p.file("run.toml", f'[studio]\nlayout = "{LAYOUT}"\n{steps}')
    return ["script", script, "--recordings", str(p.dir / "rec"), "--no-record", *extra]


def _drop_theta_end(doc: dict) -> None:
    del doc["tasks"][0]["theta_end"]


def _execute(p: Place, result: str, *extra: str) -> list[str]:
    return ["execute", result, "--trials", "1", *extra]


def _fabricate(p: Place, result: str, *extra: str) -> list[str]:
    return ["fabricate", result, "--out", str(p.dir / "wire"), *extra]


def _evaluate(p: Place, layout: str, *extra: str) -> list[str]:
    quick = ["--random-tools", "0", "--trials", "1", "--iters", "1", "--oracle-budget", "0"]
    return ["evaluate", layout, *quick, *extra]


def _experience(p: Place, rig=DEFAULT_RIG, **header: object) -> str:
    """An experience file of one (still) move for `rig`, its header changed by `header`."""
    from toolstudio.optimize.experience_file import ExecutedMove, ExperienceFile
    from toolstudio.rig.base import MoveRecord

    path = p.dir / "experience.npz"
    still = np.zeros((SIZE, SIZE), np.uint8)
    move = MoveRecord([np.zeros(2), np.zeros(2)], [still, still], [], [None, None])
    ExperienceFile.open(path, rig).append([ExecutedMove(still, move)])
    if header:
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
        doc = json.loads(arrays["header"].tobytes()) | header
        arrays["header"] = np.frombuffer(json.dumps(doc).encode(), np.uint8)
        np.savez_compressed(path, **arrays)
    return str(path)


def _cut(path: str) -> str:
    """`path` cut off halfway, as a copy interrupted mid-file leaves it."""
    data = Path(path).read_bytes()
    Path(path).write_bytes(data[: len(data) // 2])
    return path


def _export(p: Place, source: str, fmt: str = "lerobot") -> list[str]:
    return ["export-dataset", source, "--format", fmt, "--out", str(p.dir / "export")]


def _foreign_rig():
    import dataclasses

    from toolstudio.config import ArmConfig

    return dataclasses.replace(DEFAULT_RIG, arm=ArmConfig(link_lengths=(0.16, 0.10)))


def _pickle_model(p: Place) -> str:
    import torch

    path = p.dir / "pickled.pt"
    torch.save({"format": "toolstudio-toolnet-checkpoint", "x": np.zeros(3)}, path)
    return str(path)


def _edited_dataset(p: Place, kind: bytes, edit: Callable[[dict, bytearray], None]) -> str:
    """A copy of the good dataset with the first record of `kind` (meta and array bytes) edited
    by `edit`, framed and CRC'd again, so only what `edit` changed is wrong ("H": the header)."""
    import struct

    from toolstudio.data.fileformat import KIND_HEADER, DatasetWriter, scan

    scanned = scan(p.dataset)
    raw = p.dataset.read_bytes()
    header = json.loads(json.dumps(scanned.header))
    if kind == KIND_HEADER:
        edit(header, bytearray())
    out = p.dir / "edited.tsd"
    with DatasetWriter.create(out, header) as writer:
        done = kind == KIND_HEADER
        for ref in scanned.records:
            payload = raw[ref.offset : ref.offset + ref.length]
            if ref.kind == kind and not done:
                (n,) = struct.unpack_from("<I", payload)
                meta, arrays = json.loads(payload[4 : 4 + n]), bytearray(payload[4 + n :])
                edit(meta, arrays)
                blob = json.dumps(meta).encode()
                payload = struct.pack("<I", len(blob)) + blob + bytes(arrays)
                done = True
            writer.write(ref.kind, payload)
    return str(out)


def _nan_first_theta(meta: dict, arrays: bytearray) -> None:
    arrays[0:8] = np.array([np.nan], "<f8").tobytes()  # thetas come first in a move record


def _rig_values(header: dict, _arrays: bytearray) -> None:
    header["rig"]["arm"]["link_lengths"] = [-1, 1e308]


BAD_INPUTS: list[BadInput] = [
    # -- the command line itself (argparse) ---------------------------------------------------
    BadInput("unknown-command", lambda p: ["frobnicate"], "invalid choice"),
    BadInput("unknown-option", lambda p: ["train", "--frobnicate"], "--frobnicate"),
    BadInput("epochs-not-a-number", lambda p: _train(p, "--epochs", "abc"), "--epochs"),
    BadInput("mode-not-a-choice", lambda p: _optimize(p, str(LAYOUT), "--mode", "x"), "--mode"),
    BadInput("tools-not-a-number", lambda p: ["collect", "--tools", "many"], "--tools"),
    BadInput("trials-float", lambda p: ["execute", "r", "--trials", "1.5"], "--trials"),
    # -- train ----------------------------------------------------------------------------------
    BadInput("train-no-data", lambda p: ["train", "--out", str(p.dir / "m.pt")], "--data"),
    BadInput("train-data-missing", lambda p: _train(p, data=str(p.dir / "no.tsd")), "no.tsd"),
    BadInput("train-data-folder", lambda p: _train(p, data=p.folder("ds")), "folder"),
    BadInput("train-data-text", lambda p: _train(p, data=p.file("t.tsd", "hello\n")), "t.tsd"),
    BadInput("train-data-truncated", lambda p: _train(p, data=str(p.truncated)), "--resume"),
    BadInput("train-out-folder", lambda p: _train(p, out=p.folder("m.pt")), "--out"),
    BadInput("train-out-readonly", lambda p: _train(p, out=p.readonly("m.pt")), "--out"),
    BadInput(
        "train-out-under-a-file",
        lambda p: _train(p, out=p.file("f", "x") + "/m.pt"),
        "not a folder",
    ),
    BadInput("train-out-not-pt", lambda p: _train(p, out=str(p.dir / "m.bin")), ".pt"),
    BadInput("train-out-exists", lambda p: _train(p, out=p.file("m.pt", "mine")), "--force"),
    BadInput("train-epochs-zero", lambda p: _train(p, "--epochs", "0"), "--epochs"),
    BadInput("train-batch-one", lambda p: _train(p, "--batch", "1"), "--batch"),
    BadInput("train-lr-negative", lambda p: _train(p, "--lr", "-0.1"), "--lr"),
    BadInput("train-lr-nan", lambda p: _train(p, "--lr", "nan"), "--lr"),
    BadInput("train-val-fraction", lambda p: _train(p, "--val-fraction", "1.5"), "--val-fraction"),
    BadInput("train-threads-zero", lambda p: _train(p, "--threads", "0"), "--threads"),
    BadInput("train-c-add-negative", lambda p: _train(p, "--c-add", "-3"), "--c-add"),
    BadInput("train-init-missing", lambda p: _train(p, "--init", str(p.dir / "no.pt")), "no.pt"),
    BadInput("train-init-text", lambda p: _train(p, "--init", p.file("i.pt", "hello\n")), "i.pt"),
    BadInput(
        "train-init-with-resume",
        lambda p: _train(p, "--init", p.file("i.pt", "x"), "--resume"),
        "--init and --resume",
    ),
    BadInput(
        "train-experience-other-rig",
        lambda p: _train(p, "--experience", _experience(p, _foreign_rig())),
        "another rig",
    ),
    BadInput(
        "train-experience-missing",
        lambda p: _train(p, "--experience", str(p.dir / "none.npz")),
        "none.npz",
    ),
    BadInput(
        "train-experience-schema",
        lambda p: _train(p, "--experience", _experience(p, schema="other")),
        "not an experience file",
    ),
    BadInput(
        "train-config-missing", lambda p: _train(p, "--config", str(p.dir / "s.toml")), "s.toml"
    ),
    BadInput(
        "train-config-unknown-key",
        lambda p: _train(p, "--config", p.file("s.toml", "epoch = 3\n")),
        "epoch",
    ),
    BadInput(
        "train-config-wrong-type",
        lambda p: _train(p, "--config", p.file("s.toml", 'batch = "big"\n')),
        "batch",
    ),
    BadInput(
        "train-config-binary",
        lambda p: _train(p, "--config", p.file("s.toml", b"\x89PNG\r\n\x1a\n\xff\xfe")),
        "not a text file",
    ),
    BadInput(
        "train-data-tool-without-image-size",
        lambda p: _train(p, data=_edited_dataset(p, b"T", lambda m, a: m.pop("image_size"))),
        "image_size",
    ),
    BadInput(
        "train-data-nan-thetas",
        lambda p: _train(p, data=_edited_dataset(p, b"M", _nan_first_theta)),
        "NaN",
    ),
    BadInput(
        "train-data-rig-impossible",
        lambda p: _train(p, data=_edited_dataset(p, b"H", _rig_values)),
        "link_lengths",
    ),
    BadInput("train-data-dev-zero", lambda p: _train(p, data="/dev/zero"), "character device"),
    BadInput("train-lr-inf", lambda p: _train(p, "--lr", "inf"), "--lr"),
    BadInput("train-seed-negative", lambda p: _train(p, "--seed", "-1"), "--seed"),
    # -- collect --------------------------------------------------------------------------------
    BadInput("collect-out-folder", lambda p: _collect(p, out=p.folder("d.tsd")), "--out"),
    BadInput("collect-out-readonly", lambda p: _collect(p, out=p.readonly("d.tsd")), "--out"),
    BadInput("collect-out-exists", lambda p: _collect(p, out=p.file("d.tsd", "x")), "--resume"),
    BadInput("collect-tools-negative", lambda p: _collect(p, "--tools", "-1"), "--tools"),
    BadInput("collect-tools-zero", lambda p: _collect(p, "--tools", "0"), "--tools"),
    BadInput("collect-tools-huge", lambda p: _collect(p, "--tools", "1000000000"), "--tools"),
    BadInput("collect-seed-negative", lambda p: _collect(p, "--seed", "-1"), "--seed"),
    BadInput(
        "collect-rig-negative-link",
        lambda p: _collect(p, "--rig", p.file("rig.toml", "[arm]\nlink_lengths = [-0.1, 0.1]\n")),
        "positive",
    ),
    BadInput(
        "collect-preview-only-negative-frames",
        lambda p: [
            "collect",
            "--preview-only",
            _edited_dataset(p, b"M", lambda m, a: m.update(n_frames=-3)),
            str(p.dir / "p.png"),
        ],
        "n_frames",
    ),
    BadInput(
        "collect-preview-only-fifo",
        lambda p: ["collect", "--preview-only", p.fifo("d.tsd"), str(p.dir / "p.png")],
        "FIFO",
    ),
    BadInput("collect-workers-zero", lambda p: _collect(p, "--workers", "0"), "--workers"),
    BadInput("collect-rig-missing", lambda p: _collect(p, "--rig", "nope.toml"), "nope.toml"),
    BadInput(
        "collect-rig-not-toml",
        lambda p: _collect(p, "--rig", p.file("rig.toml", "[arm\n")),
        "TOML",
    ),
    BadInput(
        "collect-rig-not-a-number",
        lambda p: _collect(p, "--rig", p.file("rig.toml", '[arm]\nlink_lengths = ["a", 1]\n')),
        "link_lengths",
    ),
    BadInput(
        "collect-rig-unknown-key",
        lambda p: _collect(p, "--rig", p.file("rig.toml", "[arm]\nlinks = 2\n")),
        "links",
    ),
    BadInput("collect-c-changed-negative", lambda p: _collect(p, "--c-changed", "-1"), "C_changed"),
    BadInput(
        "collect-preview-only-missing",
        lambda p: ["collect", "--preview-only", "no.tsd", str(p.dir / "p.png")],
        "no.tsd",
    ),
    BadInput(
        "collect-preview-only-not-a-dataset",
        lambda p: ["collect", "--preview-only", p.file("x.tsd", "hi"), str(p.dir / "p.png")],
        "x.tsd",
    ),
    BadInput(
        "collect-preview-readonly",
        lambda p: _collect(p, "--preview", p.readonly("p.png")),
        "--preview",
    ),
    BadInput(
        "collect-resume-other-seed",
        lambda p: [
            *_collect(p, out=str(shutil.copy(p.dataset, p.dir / "d.tsd"))),
            "--resume",
            "--seed",
            "99",
        ],
        "seed",
    ),
    # -- optimize: the layout -------------------------------------------------------------------
    BadInput("layout-missing", lambda p: _optimize(p, "nope.toml"), "does not exist"),
    BadInput("layout-folder", lambda p: _optimize(p, p.folder("lay")), "folder"),
    BadInput(
        "layout-binary",
        lambda p: _optimize(p, p.file("b.toml", bytes(range(256)))),
        "not a text file",
    ),
    BadInput("layout-not-toml", lambda p: _optimize(p, p.layout("name = \n")), "TOML"),
    BadInput(
        "layout-non-numeric-coordinates",
        lambda p: _optimize(p, p.layout(TASK.replace("[0.10, 0.40]", '["a", 0.40]'))),
        "'start'",
    ),
    BadInput(
        "layout-nan-coordinate",
        lambda p: _optimize(p, p.layout(TASK.replace("[0.10, 0.40]", "[nan, 0.40]"))),
        "'start'",
    ),
    BadInput(
        "layout-three-coordinates",
        lambda p: _optimize(p, p.layout(TASK.replace("[0.00, 0.28]", "[0.0, 0.28, 1.0]"))),
        "'target'",
    ),
    BadInput(
        "layout-task-not-a-table", lambda p: _optimize(p, p.layout("task = [1, 2]\n")), "task"
    ),
    BadInput("layout-no-task", lambda p: _optimize(p, p.layout('name = "x"\n')), "[[task]]"),
    BadInput(
        "layout-unknown-key", lambda p: _optimize(p, p.layout("colour = 1\n" + TASK)), "colour"
    ),
    BadInput(
        "layout-bad-rig-table",
        lambda p: _optimize(p, p.layout(TASK + '[rig.arm]\nlink_lengths = "long"\n')),
        "link_lengths",
    ),
    BadInput("layout-rig-not-a-table", lambda p: _optimize(p, p.layout("rig = 3\n" + TASK)), "rig"),
    BadInput(
        "layout-rig-unknown-section",
        lambda p: _optimize(p, p.layout(TASK + "[rig.gripper]\nforce = 1\n")),
        "gripper",
    ),
    BadInput(
        "layout-start-outside-workspace",
        lambda p: _optimize(p, p.layout(TASK.replace("[0.10, 0.40]", "[0.90, 0.40]"))),
        "outside the workspace",
    ),
    BadInput(
        "layout-duplicate-task-names", lambda p: _optimize(p, p.layout(TASK + TASK)), "unique"
    ),
    BadInput(
        "layout-deeply-nested",
        lambda p: _optimize(p, p.layout("a = " + "[" * 100_000 + "]" * 100_000 + "\n")),
        "nested too deeply",
    ),
    BadInput("layout-dev-zero", lambda p: _optimize(p, "/dev/zero"), "character device"),
    BadInput("layout-fifo", lambda p: _optimize(p, p.fifo("pipe.toml")), "FIFO"),
    BadInput(
        "layout-too-large",
        lambda p: _optimize(p, p.sparse("huge.toml", MAX_INPUT_BYTES + 1)),
        "too large",
    ),
    BadInput(
        "layout-schema-version-a-string",
        lambda p: _optimize(p, p.layout('schema_version = "1"\n' + TASK)),
        "must be a whole number",
        absent="newer",
    ),
    BadInput(
        "layout-too-many-tasks",
        lambda p: _optimize(
            p, p.layout("".join(TASK.replace('"a"', f'"t{i}"') for i in range(10_000)))
        ),
        "split it",
    ),
    BadInput(
        "layout-huge-coordinate-is-cut-short",
        lambda p: _optimize(p, p.layout(TASK.replace("[0.10, 0.40]", str([0.1] * 200_000)))),
        "characters)",
    ),
    BadInput(
        "layout-rig-negative-link",
        lambda p: _optimize(p, p.layout(TASK + "[rig.arm]\nlink_lengths = [-0.15, 0.1]\n")),
        "link_lengths must be positive",
    ),
    BadInput(
        "layout-newer-schema",
        lambda p: _optimize(p, p.layout("schema_version = 9\n" + TASK)),
        "schema_version",
    ),
    # -- optimize: outputs and options ----------------------------------------------------------
    BadInput(
        "optimize-out-is-a-file",
        lambda p: [*_optimize(p, str(LAYOUT)), "--out", p.file("run", "mine")],
        "--out",
    ),
    BadInput(
        "optimize-out-readonly",
        lambda p: [*_optimize(p, str(LAYOUT)), "--out", p.readonly("run")],
        "--out",
    ),
    BadInput(
        "optimize-rrd-is-a-folder",
        lambda p: _optimize(p, str(LAYOUT), "--rrd", p.folder("rec.rrd")),
        "--rrd",
    ),
    BadInput(
        "optimize-trajectory-nan",
        lambda p: _optimize(p, str(LAYOUT), "--mode", "tool", "--trajectory", "nan,0,0,0"),
        "NaN",
    ),
    BadInput(
        "optimize-batch-huge",
        lambda p: _optimize(p, str(LAYOUT), "--batch", "1000000000"),
        "--batch",
    ),
    BadInput(
        "optimize-seed-negative", lambda p: _optimize(p, str(LAYOUT), "--seed", "-1"), "--seed"
    ),
    BadInput(
        "model-dev-zero",
        lambda p: _optimize(p, str(LAYOUT), "--model", "/dev/zero"),
        "character device",
    ),
    BadInput(
        "tool-json-dev-zero",
        lambda p: _optimize(p, str(LAYOUT), "--mode", "trajectory", "--tool", "/dev/zero"),
        "character device",
    ),
    BadInput(
        "tool-json-deeply-nested",
        lambda p: _optimize(
            p,
            str(LAYOUT),
            "--mode",
            "trajectory",
            "--tool",
            p.file("w.json", "[" * 100_000 + "]" * 100_000),
        ),
        "nested too deeply",
    ),
    BadInput(
        "optimize-trajectory-not-numbers",
        lambda p: _optimize(p, str(LAYOUT), "--mode", "tool", "--trajectory", "a,b,c,d"),
        "a,b,c,d",
    ),
    BadInput(
        "optimize-trajectory-three-numbers",
        lambda p: _optimize(p, str(LAYOUT), "--mode", "tool", "--trajectory", "0,0.1,0.2"),
        "0,0.1,0.2",
    ),
    BadInput(
        "optimize-tool-missing",
        lambda p: _optimize(p, str(LAYOUT), "--mode", "trajectory", "--tool", "no.png"),
        "no.png",
    ),
    BadInput(
        "tool-png-all-white",
        lambda p: _tool_png(p, np.full((SIZE, SIZE), 255, np.uint8)),
        "solid",
    ),
    BadInput("tool-png-solid-colour", lambda p: _tool_png(p, _solid_rgb()), "solid"),
    BadInput(
        "tool-png-all-black", lambda p: _tool_png(p, np.zeros((SIZE, SIZE), np.uint8)), "black"
    ),
    BadInput(
        "tool-png-no-stroke-from-mount", lambda p: _tool_png(p, _no_stroke_from_mount()), "mount"
    ),
    BadInput("tool-png-wrong-size", lambda p: _tool_png(p, np.zeros((32, 48), np.uint8)), "64×64"),
    BadInput(
        "tool-png-not-an-image",
        lambda p: _optimize(
            p, str(LAYOUT), "--mode", "trajectory", "--tool", p.file("t.png", "text")
        ),
        "not a readable image",
    ),
    BadInput(
        "tool-json-garbage",
        lambda p: _optimize(
            p, str(LAYOUT), "--mode", "trajectory", "--tool", p.file("w.json", "{points")
        ),
        "w.json",
    ),
    BadInput(
        "tool-json-nan-points",
        lambda p: _optimize(
            p,
            str(LAYOUT),
            "--mode",
            "trajectory",
            "--tool",
            p.file("w.json", '{"points": [[0, 0], [NaN, 0.1]]}'),
        ),
        "NaN",
    ),
    BadInput(
        "tool-json-points-not-pairs",
        lambda p: _optimize(
            p, str(LAYOUT), "--mode", "trajectory", "--tool", p.file("w.json", '{"points": 3}')
        ),
        "points",
    ),
    BadInput("model-missing", lambda p: _optimize(p, str(LAYOUT), "--model", "no.pt"), "no.pt"),
    BadInput(
        "model-text-file",
        lambda p: _optimize(p, str(LAYOUT), "--model", p.file("m.pt", "weights")),
        "cannot be read",
    ),
    BadInput(
        "model-pickled-objects",
        lambda p: _optimize(p, str(LAYOUT), "--model", _pickle_model(p)),
        "pickled",
        absent="weights_only",
    ),
    BadInput(
        "model-is-a-folder",
        lambda p: _optimize(p, str(LAYOUT), "--model", p.folder("m.pt")),
        "folder",
    ),
    BadInput(
        "optimize-verify-negative",
        lambda p: _optimize(p, str(LAYOUT), "--verify", "-1"),
        "--verify",
    ),
    BadInput(
        "optimize-rounds-zero", lambda p: _optimize(p, str(LAYOUT), "--rounds", "0"), "--rounds"
    ),
    BadInput(
        "optimize-data-not-a-dataset",
        lambda p: _optimize(p, str(LAYOUT), "--variant", "paper", "--data", p.file("d.tsd", "x")),
        "d.tsd",
    ),
    BadInput(
        "optimize-config-missing",
        lambda p: _optimize(p, str(LAYOUT), "--config", str(p.dir / "s.toml")),
        "s.toml",
    ),
    BadInput(
        "optimize-config-unknown-key",
        lambda p: _optimize(p, str(LAYOUT), "--config", p.file("s.toml", "iterations = 3\n")),
        "iterations",
    ),
    BadInput(
        "optimize-config-wrong-type",
        lambda p: _optimize(p, str(LAYOUT), "--config", p.file("s.toml", 'seed = "one"\n')),
        "seed",
    ),
    BadInput(
        "optimize-config-not-toml",
        lambda p: _optimize(p, str(LAYOUT), "--config", p.file("s.toml", "iters = = 3\n")),
        "s.toml",
    ),
    BadInput(
        "optimize-config-without-layout",
        lambda p: ["optimize", "--config", p.file("s.toml", f'out = "{p.dir / "run"}"\n')],
        "LAYOUT is required",
    ),
    BadInput(
        "optimize-experience-other-rig",
        lambda p: _optimize(p, str(LAYOUT), "--experience", _experience(p, _foreign_rig())),
        "another rig",
    ),
    BadInput(
        "optimize-experience-other-version",
        lambda p: _optimize(p, str(LAYOUT), "--experience", _experience(p, version=99)),
        "version 99",
    ),
    BadInput(
        "optimize-experience-corrupt",
        lambda p: _optimize(p, str(LAYOUT), "--experience", p.file("e.npz", "hello\n")),
        "e.npz",
    ),
    BadInput(
        "optimize-experience-folder",
        lambda p: _optimize(p, str(LAYOUT), "--experience", p.folder("e.npz")),
        "folder",
    ),
    BadInput(
        "optimize-experience-paper-variant",
        lambda p: _optimize(
            p, str(LAYOUT), "--variant", "paper", "--experience", str(p.dir / "e.npz")
        ),
        "--variant toolstudio",
    ),
    # -- fabricate ------------------------------------------------------------------------------
    BadInput("fabricate-result-missing", lambda p: _fabricate(p, "no-run"), "no-run"),
    BadInput(
        "fabricate-result-without-theta-end",
        lambda p: _fabricate(p, p.result_copy(_drop_theta_end)),
        "theta_end",
    ),
    BadInput(
        "fabricate-result-extra-key",
        lambda p: _fabricate(p, p.result_copy(lambda d: d.update(colour="red"))),
        "colour",
    ),
    BadInput(
        "fabricate-result-extra-task-key",
        lambda p: _fabricate(p, p.result_copy(lambda d: d["tasks"][0].update(speed=1))),
        "speed",
    ),
    BadInput(
        "fabricate-result-theta-not-numbers",
        lambda p: _fabricate(p, p.result_copy(lambda d: d["tasks"][0].update(theta_start="0"))),
        "theta_start",
    ),
    BadInput(
        "fabricate-result-not-json",
        lambda p: _fabricate(p, p.file("run/result.json", "{")),
        "JSON",
    ),
    BadInput(
        "fabricate-result-a-list",
        lambda p: _fabricate(p, p.file("run/result.json", "[]")),
        "result",
    ),
    BadInput(
        "fabricate-folder-without-result", lambda p: _fabricate(p, p.folder("empty")), "optimize"
    ),
    BadInput(
        "fabricate-tool-png-missing",
        lambda p: _fabricate(p, p.result_copy(lambda d: d.update(tool_image="gone.png"))),
        "gone.png",
    ),
    BadInput(
        "fabricate-out-is-a-file",
        lambda p: [*_fabricate(p, str(p.result)), "--out", p.file("wire", "mine")],
        "--out",
    ),
    BadInput(
        "fabricate-out-readonly",
        lambda p: [*_fabricate(p, str(p.result)), "--out", p.readonly("wire")],
        "--out",
    ),
    BadInput(
        "fabricate-springback-zero",
        lambda p: _fabricate(p, str(p.result), "--springback", "0"),
        "--springback",
    ),
    BadInput(
        "fabricate-png-all-black",
        lambda p: _fabricate(p, p.png("t.png", np.zeros((SIZE, SIZE), np.uint8))),
        "all black",
    ),
    BadInput(
        "fabricate-png-rig-missing",
        lambda p: _fabricate(
            p, p.png("t.png", np.zeros((SIZE, SIZE), np.uint8)), "--rig", "r.toml"
        ),
        "r.toml",
    ),
    BadInput(
        "fabricate-rig-with-a-result",
        lambda p: _fabricate(p, str(p.result), "--rig", "r.toml"),
        "--rig",
    ),
    # -- execute --------------------------------------------------------------------------------
    BadInput("execute-result-missing", lambda p: _execute(p, "no-run"), "no-run"),
    BadInput(
        "execute-result-without-theta-end",
        lambda p: _execute(p, p.result_copy(_drop_theta_end)),
        "theta_end",
    ),
    BadInput(
        "execute-result-extra-key",
        lambda p: _execute(p, p.result_copy(lambda d: d.update(colour="red"))),
        "colour",
    ),
    BadInput(
        "execute-seed-negative",
        lambda p: _execute(p, str(p.result), "--seed", "-1"),
        "--seed",
    ),
    BadInput(
        "execute-trials-huge",
        lambda p: ["execute", str(p.result), "--trials", "1000000000"],
        "--trials",
    ),
    BadInput(
        "execute-result-nan-theta",
        lambda p: _execute(
            p, p.result_copy(lambda d: d["tasks"][0].update(theta_start=[float("nan"), 0.0]))
        ),
        "finite",
    ),
    BadInput(
        "execute-trials-zero", lambda p: ["execute", str(p.result), "--trials", "0"], "--trials"
    ),
    BadInput(
        "execute-out-is-a-folder",
        lambda p: _execute(p, str(p.result), "--out", p.folder("ex")),
        "--out",
    ),
    BadInput(
        "execute-out-readonly",
        lambda p: _execute(p, str(p.result), "--out", p.readonly("ex.json")),
        "--out",
    ),
    BadInput(
        "execute-wire-missing",
        lambda p: _execute(p, str(p.result), "--wire", str(p.dir / "w.json")),
        "w.json",
    ),
    BadInput(
        "execute-wire-and-as-given",
        lambda p: _execute(p, str(p.result), "--wire", "w.json", "--as-given"),
        "--as-given",
    ),
    # -- evaluate and reproduce -----------------------------------------------------------------
    BadInput(
        "evaluate-layout-binary",
        lambda p: _evaluate(p, p.file("b.toml", b"\xff\xd8\xff\xe0"), "--out", str(p.dir / "ev")),
        "not a text file",
    ),
    BadInput("evaluate-no-out", lambda p: _evaluate(p, str(LAYOUT)), "--out"),
    BadInput(
        "evaluate-out-is-a-file",
        lambda p: _evaluate(p, str(LAYOUT), "--out", p.file("ev", "mine")),
        "--out",
    ),
    BadInput(
        "evaluate-out-readonly",
        lambda p: _evaluate(p, str(LAYOUT), "--out", p.readonly("ev")),
        "--out",
    ),
    BadInput(
        "evaluate-trials-zero",
        lambda p: [*_evaluate(p, str(LAYOUT), "--out", str(p.dir / "ev")), "--trials", "0"],
        "--trials",
    ),
    BadInput(
        "evaluate-iters-zero",
        lambda p: [*_evaluate(p, str(LAYOUT), "--out", str(p.dir / "ev")), "--iters", "0"],
        "--iters",
    ),
    BadInput(
        "evaluate-config-not-a-choice",
        lambda p: _evaluate(
            p,
            str(LAYOUT),
            "--out",
            str(p.dir / "ev"),
            "--config",
            p.file("s.toml", 'variant = "x"\n'),
        ),
        "variant",
    ),
    BadInput(
        "reproduce-out-is-a-file", lambda p: ["reproduce", "--out", p.file("rep", "mine")], "--out"
    ),
    BadInput(
        "reproduce-model-pickled",
        lambda p: ["reproduce", "--out", str(p.dir / "rep"), "--model", _pickle_model(p)],
        "pickled",
    ),
    # -- script ---------------------------------------------------------------------------------
    BadInput("script-missing", lambda p: ["script", str(p.dir / "no.toml")], "no.toml"),
    BadInput("script-folder", lambda p: ["script", p.folder("s.toml")], "folder"),
    BadInput("script-binary", lambda p: ["script", p.file("s.toml", b"\x00\xff\x00")], "s.toml"),
    BadInput(
        "script-export-escapes",
        lambda p: _script(p, '[[step]]\naction = "export"\npath = "../out.zip"\n'),
        "outside",
    ),
    BadInput(
        "script-snapshot-escapes",
        lambda p: _script(p, '[[step]]\naction = "snapshot"\npath = "rec/../../s.png"\n'),
        "outside",
    ),
    BadInput(
        "script-snapshot-absolute",
        lambda p: _script(p, '[[step]]\naction = "snapshot"\npath = "/tmp/s.png"\n'),
        "outside",
    ),
    BadInput(
        "script-summary-escapes",
        lambda p: _script(
            p, '[[step]]\naction = "select_task"\nname = "a"\n', "--summary", "../s.json"
        ),
        "--summary",
    ),
    BadInput(
        "script-snapshot-not-an-image-name",
        lambda p: _script(p, '[[step]]\naction = "snapshot"\npath = "shot.xyz"\n'),
        "snapshot",
    ),
    BadInput(
        "script-batch-inf",
        lambda p: _script(p, '[[step]]\naction = "settings"\nbatch = inf\n'),
        "batch",
    ),
    BadInput(
        "script-batch-huge",
        lambda p: _script(p, '[[step]]\naction = "settings"\nbatch = 1000000000\n'),
        "batch",
    ),
    BadInput("script-fifo", lambda p: ["script", p.fifo("s.toml")], "FIFO"),
    BadInput(
        "script-world-unknown",
        lambda p: _script(p, 'world = "moon"\n[[step]]\naction = "optimize"\n'),
        "'moon' is neither a file nor a shipped world",
    ),
    BadInput(
        "script-world-not-text",
        lambda p: _script(p, 'world = 3\n[[step]]\naction = "optimize"\n'),
        "world must be a name",
    ),
    BadInput(
        "script-world-flag-unknown",
        lambda p: _script(p, '[[step]]\naction = "optimize"\n', "--world", "moon"),
        "'moon' is neither a file nor a shipped world",
    ),
    BadInput(
        "script-unknown-action",
        lambda p: _script(p, '[[step]]\naction = "dance"\n'),
        "dance",
    ),
    # -- calibrate and studio -------------------------------------------------------------------
    BadInput(
        "calibrate-points-malformed",
        lambda p: ["calibrate", "--playback", "x.db3", "--points", "0.1,0.4"],
        "x,y:u,v",
    ),
    BadInput(
        "calibrate-playback-missing",
        lambda p: [
            "calibrate",
            "--playback",
            str(p.dir / "none.db3"),
            "--points",
            *["0,0.1:1,1", "0.1,0.1:2,1", "0.1,0.2:2,2", "0,0.2:1,2"],
        ],
        "none.db3",
    ),
    # -- worlds ---------------------------------------------------------------------------------
    BadInput(
        "fit-world-no-stand-in",
        lambda p: ["fit-world", "--out", str(p.dir / "w.toml")],
        "--stand-in",
    ),
    BadInput(
        "fit-world-too-many-probes",
        lambda p: ["fit-world", "--stand-in", "slippery", "--probes", "21", "--out", "w.toml"],
        "--probes",
    ),
    BadInput(
        "fit-world-unknown-world",
        lambda p: ["fit-world", "--stand-in", "moon", "--out", str(p.dir / "w.toml")],
        "moon",
    ),
    BadInput(
        "execute-world-dev-zero",
        lambda p: _execute(p, str(p.result), "--world", "/dev/zero"),
        "character device",
    ),
    BadInput(
        "execute-world-on-a-real-rig",
        lambda p: ["execute", str(p.dir), "--world", "slippery", "--backend", "real"],
        "--world",
    ),
    # -- merge, export-dataset, hub ---------------------------------------------------------------
    BadInput(
        "merge-part-missing",
        lambda p: ["merge", str(p.dir / "none-0.tsd"), "--out", str(p.dir / "m.tsd")],
        "none-0.tsd",
    ),
    BadInput(
        "merge-part-not-a-dataset",
        lambda p: ["merge", p.file("junk.tsd", b"junk"), "--out", str(p.dir / "m.tsd")],
        "junk.tsd",
    ),
    BadInput(
        "export-dataset-unknown-format",
        lambda p: ["export-dataset", str(p.dataset), "--format", "csv", "--out", "x"],
        "csv",
    ),
    BadInput(
        "export-dataset-missing",
        lambda p: ["export-dataset", str(p.dir / "none.tsd"), "--format", "hdf5", "--out", "x"],
        "none.tsd",
    ),
    BadInput(
        "export-dataset-json-not-an-execution-record",
        lambda p: _export(p, p.file("r.json", '{"verdict": "success"}')),
        "r.json",
    ),
    BadInput(
        "export-dataset-execution-record-of-another-schema",
        lambda p: _export(p, p.file("e.json", '{"schema_version": 1, "tasks": []}')),
        "schema 1",
    ),
    BadInput(
        "export-dataset-execution-record-as-hdf5",
        lambda p: _export(p, p.file("e.json", "{}"), "hdf5"),
        "--format lerobot",
    ),
    BadInput(
        "export-dataset-truncated-experience-file",
        lambda p: _export(p, _cut(_experience(p))),
        "experience.npz",
    ),
    BadInput(
        "hub-push-missing-file",
        lambda p: ["hub", "push", str(p.dir / "none.pt"), "--repo", "lab/model"],
        "none.pt",
    ),
    BadInput("studio-port-out-of-range", lambda p: ["studio", "--port", "70000"], "--port"),
    BadInput("studio-model-missing", lambda p: ["studio", "--model", "no.pt"], "no.pt"),
    BadInput(
        "studio-world-unknown",
        lambda p: ["studio", "--world", "moon"],
        "'moon' is neither a file nor a shipped world",
    ),
    BadInput(
        "studio-world-mujoco",
        lambda p: ["studio", "--world", "mujoco"],
        "live scene cannot show" if importlib.util.find_spec("mujoco") else "needs MuJoCo",
    ),
    BadInput(
        "studio-world-on-a-real-rig",
        lambda p: ["studio", "--world", "slippery", "--backend", "real"],
        "--world is a simulated rig",
    ),
    BadInput("view-missing-run", lambda p: ["view", str(p.dir / "none")], "none"),
    BadInput("view-not-a-recording", lambda p: ["view", p.file("r.json", "{}")], "r.json"),
    BadInput("view-port-out-of-range", lambda p: ["view", str(p.dir), "--port", "70000"], "--port"),
]
