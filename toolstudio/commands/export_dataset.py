"""Export a `.tsd` dataset, executed trials or an experience file as LeRobot v3 (or HDF5).

The input's kind is read from its first bytes (`writer.sniff`): a `.tsd` of `collect` exports
as LeRobot v3 (parquet, PNG frames) or HDF5 (one group per move); an execution record
(`execution.json` of `execute` or the studio's Execute) as state-only LeRobot episodes, one per
trial; an experience file (`optimize --experience`) as LeRobot episodes, one per executed push.
Needs the `export` extra (pyarrow, h5py): pip install 'toolstudio[export]'. The export is
written into a temporary sibling and moved into place whole; an existing non-empty --out is
replaced only with --force. docs/dataset.md, "Exporting", has the layouts.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "dataset",
        help="a .tsd of toolstudio collect, an execution.json of toolstudio execute, or an "
        "experience file of optimize --experience (recognised by its content)",
    )
    p.add_argument(
        "--format",
        required=True,
        help="lerobot (LeRobot v3: parquet + PNG frames) or hdf5 (.tsd datasets only)",
    )
    p.add_argument("--out", required=True, help="directory to write the export into")
    p.add_argument(
        "--force", action="store_true", help="replace a non-empty --out (default: refuse)"
    )


def run(args: argparse.Namespace) -> int:
    from toolstudio.cli import UserError
    from toolstudio.data.export import ExportError, export_dataset, export_episodes, sniff
    from toolstudio.data.export.trials import execution_source
    from toolstudio.optimize.experience_export import experience_source

    path = Path(args.dataset)
    kind = sniff(path) if path.is_file() else "dataset"  # a missing file: the dataset's line
    readers = {"execution": execution_source, "experience": experience_source}
    try:
        if kind == "dataset":
            out = export_dataset(path, args.format, args.out, force=args.force)
        else:
            out = export_episodes(path, args.format, args.out, readers[kind], force=args.force)
    except ExportError as exc:
        raise UserError(str(exc)) from exc
    what = {"dataset": "", "execution": " (executed trials)", "experience": " (experience)"}
    print(f"wrote {args.format} export of {args.dataset}{what[kind]} to {out}")
    return 0
