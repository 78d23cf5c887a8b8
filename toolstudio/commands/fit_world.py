"""Fit the simulator to the rig: a world file from a few executed pushes of known wires.

Examples:
  toolstudio fit-world --backend real --rig-config configs/real-rig.toml --out worlds/my-rig.toml
  toolstudio fit-world --stand-in slippery --out fitted.toml      # a shifted world stands in
  toolstudio optimize layouts/push-lateral.toml --world fitted.toml --out runs/lateral

It executes --probes pushes (≤ 20) of three known wires (straight, L, hook) on the rig, then
searches the object's table and contact friction, its size (a disc's diameter, a square's side:
--shape) and the gears' play that make the simulator's pushes end where the rig's did
(docs/worlds.md). The world file it writes is what `--world`
reads; with --stand-in the truth is known, and the fitted values are printed beside it.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from toolstudio.cli import UserError, check_writable, number, world_option
from toolstudio.limits import SEED


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.add_argument(
        "--backend",
        choices=("sim", "real", "twin"),
        default="sim",
        help="the rig the pushes run on (sim: a --stand-in world; real: a person attaches the "
        "wires and places the object)",
    )
    p.add_argument("--stand-in", metavar="NAME|FILE", help="sim: the world standing in for a rig")
    p.add_argument("--rig-config", metavar="TOML", help="--backend real: the real rig's config")
    p.add_argument(
        "--shape",
        choices=("circle", "square"),
        help="the rig's object (its size is fitted; default: the stand-in's, else circle)",
    )
    p.add_argument("--probes", type=int, default=12, help="pushes to execute (1..20, default 12)")
    p.add_argument("--seed", type=number(SEED), default=0, help="seed of the probe design")
    p.add_argument("--name", default="fitted", help="the world's name in the file")
    p.add_argument("--out", type=Path, required=True, help="the world file to write (.toml)")


def run(args: argparse.Namespace) -> int:
    from toolstudio.config import DEFAULT_RIG
    from toolstudio.rig.real import OperatorAbort, RealRigError
    from toolstudio.worldfit import (
        MAX_PROBES,
        design_probes,
        fit_world,
        replay,
        stand_in,
        true_value,
        with_shape,
        world_toml,
    )

    if not 1 <= args.probes <= MAX_PROBES:
        raise UserError(f"--probes must be 1..{MAX_PROBES}, got {args.probes}")
    if args.seed < 0:
        raise UserError(f"--seed must be ≥ 0, got {args.seed}")
    if args.backend == "sim" and args.stand_in is None:
        raise UserError("--backend sim needs --stand-in WORLD (the world standing in for a rig)")
    if args.backend != "sim" and args.stand_in is not None:
        raise UserError("--stand-in is for --backend sim: a real rig is what it is")
    out = check_writable(args.out, "--out")
    truth = world_option(args.stand_in, DEFAULT_RIG)
    base = with_shape(DEFAULT_RIG, args.shape or (truth.rig.object.shape if truth else "circle"))
    probes = design_probes(base, args.probes, args.seed)
    if not probes:
        raise UserError("no probe push moves the object on this rig's layout; check the rig")
    if truth is not None:
        observed = stand_in(truth, probes, args.seed)
    else:
        rig = _open_rig(args, base)
        try:
            observed = replay(rig, probes)
        except (RealRigError, OperatorAbort) as exc:
            raise UserError(str(exc)) from exc
        finally:
            rig.close()
    fit = fit_world(base, probes, observed, args.name)
    tmp = out.with_name(f".{out.name}.tmp")
    try:  # whole or not at all: a full disk never leaves half a world file
        tmp.write_text(world_toml(fit.world))
        tmp.replace(out)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise UserError(f"cannot write {out}: {exc}") from exc
    for key, value in fit.fitted.items():
        print(f"{key} = {value:g}{'' if truth is None else f' (truth {true_value(truth, key):g})'}")
    print(
        f"{len(probes)} pushes: final positions {fit.cost_m * 1000:.1f} mm from the rig's "
        f"(the nominal simulator: {fit.nominal_cost_m * 1000:.1f} mm), {fit.evaluations} replays"
    )
    print(f"wrote {out}: use it with --world {out}")
    return 0


def _open_rig(args: argparse.Namespace, base):
    from toolstudio.fabricate import write_wire_template
    from toolstudio.rig.backends import make_rig
    from toolstudio.rig.real import RealRigError

    try:
        return make_rig(
            args.backend, base, real_config=args.rig_config, tool_template=write_wire_template
        )
    except RealRigError as exc:
        raise UserError(str(exc)) from exc
