"""Turn an optimized tool image into a wire a person can bend.

Writes to --out: wire.json (the bent wire, its length, bends and d_chamfer against the optimized
image, the answer's verdict), bend_table.csv (feed / bend sequence from the mount end),
template.svg (1:1 on A4 or Letter pages, template-2.svg ... when it takes more, each with a 100
mm scale bar; all pages in template.pdf, to print at actual size), guide.stl and guide.3mf (a
printable bending guide, laid out to fit the printer's bed: rotated, or split into numbered
pieces that key together; the 3MF with its print settings for PrusaSlicer), preview.png,
mujoco.xml and README.md (every file, what opens it, the command that made it). An
answer that failed its simulator check (or was out of reach, or cancelled) is still fabricated,
with a warning, its verdict on every page and a FAILED-CHECK.txt (...) beside the files.
RESULT_DIR is a result of `toolstudio optimize`; a 64×64 tool image PNG works too (with the
default rig, or --rig). A wire that does not reach the paper's 150 px acceptance is still
written, marked as a best effort; --strict makes that exit 1.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from toolstudio.atomic import staged_files
from toolstudio.cli import UserError, check_range, check_writable, write_error, writing


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "result", metavar="RESULT_DIR", help="result directory of `toolstudio optimize` (or a PNG)"
    )
    parser.add_argument("--out", required=True, metavar="DIR", help="directory for the outputs")
    parser.add_argument(
        "--springback",
        type=float,
        default=1.0,
        help="over-bend factor for the bend table's bend_to_deg (1.0 = none; steel ≈ 1.05-1.2)",
    )
    parser.add_argument(
        "--bed",
        default="220x220",
        metavar="WxH",
        help="the printer's bed in mm; the guide is rotated or split to fit it (default: 220x220)",
    )
    parser.add_argument(
        "--paper",
        choices=("a4", "letter"),
        default="a4",
        help="paper the template is tiled on (default: a4)",
    )
    parser.add_argument("--rig", metavar="RIG.toml", help="rig config, only for a bare PNG")
    parser.add_argument(
        "--strict", action="store_true", help="exit 1 when the wire is only a best effort"
    )


def run(args: argparse.Namespace) -> int:
    from toolstudio.outlock import recover

    source, out = Path(args.result), Path(args.out)
    check_range("--springback", args.springback, 0.5, 2.0)
    if source.suffix.lower() != ".png":
        recover(source)  # a result a killed `optimize --force` left aside is put back first
    if not source.exists():
        raise UserError(
            f"{source} does not exist: run `toolstudio optimize ... --out DIR` first, or give "
            "a tool PNG"
        )
    check_writable(out, "--out", folder=True)
    with writing(out, "--out"):
        try:
            with staged_files(out) as stage:  # all the outputs appear together, or none does
                report = _fabricate(args, source, out, stage)
        except OSError as exc:
            raise write_error(exc, args) from exc
        _remove_stale_markers(out, report.files)
    print(report.summary())
    print(
        f"source: {report.source}; bends (deg, from the mount end): "
        + (
            ", ".join(f"{b['angle_deg']:+.0f}" for b in report.plan.to_json()["bend_list"])
            or "none"
        )
    )
    for w in report.warnings:
        print(f"warning: {w}")
    print(f"wrote {', '.join(report.files)} to {out}")
    return 1 if args.strict and not report.accepted else 0


def _fabricate(args: argparse.Namespace, source: Path, out: Path, stage: Path):
    """The fabrication of `source` (a result directory or a tool PNG), written into `stage`."""
    from toolstudio.config import DEFAULT_RIG, ConfigError, RigConfig
    from toolstudio.fabricate import Bed, FabricationError, fabricate, image_to_wire
    from toolstudio.fabricate.pipeline import PrintOptions, write_outputs
    from toolstudio.results import OptimizeResult, ResultError
    from toolstudio.wire import WireError, read_tool_image

    try:
        options = PrintOptions(Bed.parse(args.bed), args.paper)
        if source.is_file() and source.suffix.lower() == ".png":
            rig = RigConfig.load(args.rig) if args.rig else DEFAULT_RIG
            image = read_tool_image(source, rig)
            _, report = image_to_wire(image, rig)
            title = f"toolstudio wire for {source.name} - print at 100 %"
            write_outputs(report, image, rig, stage, args.springback, title, options)
            return report
        if args.rig:
            raise UserError("--rig is only for a bare PNG: a result directory carries its rig")
        result = OptimizeResult.load(source)
        if result.wire and (out / "wire.json").resolve() == (source / result.wire).resolve():
            raise UserError(
                f"--out {out} would overwrite the result's own wire {result.wire}; "
                "choose another directory"
            )
        return fabricate(source, stage, args.springback, options)
    except (FabricationError, ResultError, ConfigError, WireError) as exc:
        raise UserError(str(exc)) from exc


def _remove_stale_markers(out: Path, files: list[str]) -> None:
    """A verdict marker (`FAILED-CHECK.txt`, ...) left by an earlier fabrication into `out`
    goes once the new outputs are in: it would contradict them."""
    from toolstudio.fabricate.verdict import MARKERS

    for name in set(MARKERS.values()) - set(files):
        (out / name).unlink(missing_ok=True)
