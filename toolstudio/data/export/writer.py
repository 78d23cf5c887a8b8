"""`export_dataset`: open the source, refuse bad input up front, write the export whole."""

from __future__ import annotations

import importlib.util
from collections.abc import Callable
from pathlib import Path

from toolstudio.data.dataset import Dataset, DatasetError, open_quietly
from toolstudio.data.export.episodes import EpisodeSource
from toolstudio.data.export.source import ExportError
from toolstudio.results import write_directory

# format → (module under toolstudio.data.export, the packages it needs)
FORMATS: dict[str, tuple[str, tuple[str, ...]]] = {
    "lerobot": ("lerobot", ("pyarrow",)),
    "hdf5": ("hdf5", ("h5py",)),
}
# the file that marks a directory as an earlier export of that format (only that is replaced)
MARKERS = {"lerobot": "meta/info.json", "hdf5": "dataset.h5"}


def _writer(fmt: str) -> Callable[[Dataset, Path], None]:
    if fmt not in FORMATS:
        raise ExportError(f"unknown format {fmt!r}; choose one of {', '.join(FORMATS)}")
    module, needs = FORMATS[fmt]
    missing = [n for n in needs if importlib.util.find_spec(n) is None]
    if missing:
        raise ExportError(
            f"--format {fmt} needs {', '.join(missing)}: pip install 'toolstudio[export]'"
        )
    return importlib.import_module(f"toolstudio.data.export.{module}").write


def _check_out(out: Path, fmt: str, force: bool) -> None:
    """`out` is new, empty, or an earlier export of `fmt` (replaced only with `force`)."""
    if out.exists() and not out.is_dir():
        raise ExportError(f"--out {out} is a file; give a directory")
    marker = out / MARKERS[fmt]
    if out.is_dir() and any(out.iterdir()) and not marker.exists():
        raise ExportError(
            f"--out {out} holds other files and no {fmt} export; an export replaces its "
            "directory whole, so give a new or empty directory"
        )
    if marker.exists() and not force:
        raise ExportError(f"--out {out} holds an export; pass --force to replace it")


def sniff(path: str | Path) -> str:
    """What `path` holds, read from its first bytes (a renamed file is still recognised):
    "experience" (a zip archive: `np.savez` of `optimize --experience`), "execution" (JSON:
    an execution record) or "dataset" (anything else: opened as a `.tsd`, which says what is
    wrong with it)."""
    try:
        with Path(path).open("rb") as f:
            head = f.read(64)
    except OSError:
        return "dataset"  # unreadable: opening it as a dataset names the problem
    if head.startswith(b"PK"):
        return "experience"
    if head.lstrip().startswith(b"{"):
        return "execution"
    return "dataset"


def export_dataset(dataset: str | Path, fmt: str, out: str | Path, force: bool = False) -> Path:
    """Write `dataset` (.tsd) as `fmt` into directory `out`; returns `out`.

    Checked before anything is written: the format and its packages, the dataset (opened and
    every CRC checked) and `out` (an existing non-empty directory only with `force`).
    """
    dataset, out = Path(dataset), Path(out)
    if not dataset.is_file():  # before the packages: a missing file is the first thing to fix
        raise ExportError(
            f"no dataset at {dataset}; give a .tsd file of toolstudio collect, an "
            "execution.json of toolstudio execute or an experience file of optimize"
        )
    write = _writer(fmt)
    _check_out(out, fmt, force)
    try:
        ds = open_quietly(dataset)
    except DatasetError as exc:
        raise ExportError(str(exc)) from exc
    with ds:
        if ds.n_moves == 0:
            raise ExportError(f"{dataset} holds no kept moves; nothing to export")
        write_directory(
            out, lambda tmp: write(ds, tmp), force=True, marker=MARKERS[fmt], what="export"
        )
    return out


def export_episodes(
    path: str | Path,
    fmt: str,
    out: str | Path,
    read: Callable[[Path], EpisodeSource],
    force: bool = False,
) -> Path:
    """Write the episodes `read(path)` gives (executed trials, an experience file) as LeRobot
    v3 into `out`; returns `out`. `read` checks its whole input before anything is written."""
    path, out = Path(path), Path(out)
    _writer(fmt)  # an unknown format or a missing extra first, as for a dataset
    if fmt != "lerobot":
        raise ExportError(
            f"--format {fmt} exports .tsd datasets only; executed trials and experience files "
            "export as --format lerobot"
        )
    _check_out(out, fmt, force)
    source = read(path)
    from toolstudio.data.export.lerobot import write_source

    write_directory(
        out, lambda tmp: write_source(source, tmp), force=True, marker=MARKERS[fmt], what="export"
    )
    return out
