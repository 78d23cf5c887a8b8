"""Fit the simulator to the rig: a world file from a few executed pushes of known wires.

A person's rig is not the simulator, and a verdict judged in the wrong world overstates what
the rig will do. `toolstudio fit-world` executes up to 20 pushes of three known wires (a
straight, an L and a hook, whose moves the nominal simulator shows to move the object 2–20 cm)
on the rig, and searches the simulator's parameters that make the same pushes end where the
rig's did: the object's table and contact friction and its diameter (the mass barely changes a
quasi-static push, so it is not fitted). The search is a grid, then a coordinate refinement
with shrinking steps; the cost is the mean distance [m] between simulated and observed final
positions. The answer is a world file (`toolstudio.world`) that `optimize --world` then uses
for its check, closed loop and confirmation; its `[errors]` stay the robust trial model, for
what the fit does not capture.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from toolstudio.config import RigConfig
from toolstudio.execute import Perturbation, run_trial
from toolstudio.fabricate.rules import BendPlan, BendRules
from toolstudio.rig.base import Rig
from toolstudio.rig.sim import SimRig
from toolstudio.wire import Wire
from toolstudio.world import World

MAX_PROBES = 20
LOST = 0.2  # [m] the cost of a push that lost the object in one world and not the other
# the fitted parameters: name → (low, high) as a factor of the nominal value, and the grid
PARAMETERS = {
    "table_mu": ((0.25, 2.5), 5),
    "contact_mu": ((0.25, 2.5), 5),
    "diameter": ((0.8, 1.25), 5),
}


@dataclass(frozen=True)
class Probe:
    """One push of a known wire: the rig executes it, the simulator replays it."""

    wire: Wire
    theta_start: tuple[float, float]
    theta_end: tuple[float, float]
    start: tuple[float, float]


@dataclass(frozen=True)
class Fit:
    world: World
    cost_m: float  # mean distance of the fitted simulator's final positions from the rig's
    nominal_cost_m: float  # … and of the nominal simulator's
    evaluations: int  # simulator replays of the probe set the search made


def known_wires(rig: RigConfig) -> list[Wire]:
    """A straight, an L and a hook: bendable, and different at pushing sideways and inwards."""
    rules = BendRules.from_rig(rig)
    corners = [
        [[0.0, 0.0], [0.0, 0.15]],
        [[0.0, 0.0], [0.0, 0.10], [0.07, 0.10]],
        [[0.0, 0.0], [0.0, 0.12], [-0.05, 0.12]],
    ]
    return [BendPlan(np.array(c), rules).wire("probe") for c in corners]


def design_probes(rig: RigConfig, n: int = 14, seed: int = 0) -> list[Probe]:
    """Up to `n` sweeps of the known wires whose push moves the object 2–20 cm in the nominal
    simulator (a push that misses the object says nothing of its friction)."""
    if not 1 <= n <= MAX_PROBES:
        raise ValueError(f"probes must be 1..{MAX_PROBES}, not {n}")
    rng = np.random.default_rng([seed, 0xF17])
    lo, hi = np.asarray(rig.arm.theta_min), np.asarray(rig.arm.theta_max)
    out: list[Probe] = []
    sim = SimRig(rig)
    for _ in range(40):
        for wire, th2 in itertools.product(known_wires(rig), (-0.4, 0.0, 0.4)):
            ts = np.clip([0.6, th2], lo, hi)
            te = np.clip([-0.6, th2], lo, hi)
            xy = (float(rng.uniform(-0.25, 0.25)), float(rng.uniform(0.2, 0.45)))
            probe = Probe(wire, (float(ts[0]), float(ts[1])), (float(te[0]), float(te[1])), xy)
            (end,) = replay(sim, [probe])
            if np.all(np.isfinite(end)) and 0.02 < np.hypot(*(end - xy)) < 0.2:
                out.append(probe)
                if len(out) == n:
                    return out
    return out


def replay(rig: Rig, probes: list[Probe]) -> NDArray[np.float64]:
    """Where each probe's push leaves the object on `rig` (NaN: infeasible, or lost)."""
    size = rig.config.workspace.image_size
    target = np.zeros((size, size), np.uint8)  # the final position is what is kept
    out = np.full((len(probes), 2), np.nan)
    for k, p in enumerate(probes):
        rig.attach_tool(p.wire)
        trial = run_trial(rig, p.theta_start, p.theta_end, p.start, target)
        if not trial.infeasible:
            out[k] = trial.final_xy
    return out


def _cost(rig: RigConfig, probes: list[Probe], observed: NDArray) -> float:
    simulated = replay(SimRig(rig), probes)
    d = np.linalg.norm(simulated - observed, axis=1)
    both_lost = np.isnan(simulated).any(axis=1) & np.isnan(observed).any(axis=1)
    return float(np.mean(np.where(both_lost, 0.0, np.nan_to_num(d, nan=LOST))))


def _object(base: RigConfig, factors: dict[str, float]) -> RigConfig:
    o = base.object
    changed = {k: getattr(o, k) * f for k, f in factors.items()}
    return dataclasses.replace(base, object=dataclasses.replace(o, **changed))


def fit_world(
    base: RigConfig,
    probes: list[Probe],
    observed: NDArray,
    name: str = "fitted",
    grid: int | None = None,
) -> Fit:
    """The object's frictions and diameter that make the simulator's pushes end where the rig's
    did: a grid over `PARAMETERS` (`grid` values per parameter; None: theirs), then coordinate
    steps halved until under 1 %."""
    observed = np.asarray(observed, dtype=float)
    evaluations = 0

    def cost(f: dict[str, float]) -> float:
        nonlocal evaluations
        evaluations += 1
        return _cost(_object(base, f), probes, observed)

    axes = {k: np.geomspace(lo, hi, grid or n) for k, ((lo, hi), n) in PARAMETERS.items()}
    best, best_cost = {k: 1.0 for k in PARAMETERS}, math.inf
    for values in itertools.product(*axes.values()):
        f = dict(zip(axes, map(float, values), strict=True))
        c = cost(f)
        if c < best_cost:
            best, best_cost = f, c
    step = {
        k: (hi / lo) ** (1 / (2 * ((grid or n) - 1))) for k, ((lo, hi), n) in PARAMETERS.items()
    }
    while max(step.values()) > 1.01:
        improved = False
        for k in PARAMETERS:
            for direction in (step[k], 1 / step[k]):
                f = best | {k: best[k] * direction}
                c = cost(f)
                if c < best_cost - 1e-9:
                    best, best_cost, improved = f, c, True
        if not improved:
            step = {k: math.sqrt(s) for k, s in step.items()}
    o = _object(base, best).object
    fitted: dict[str, Any] = {k: round(float(getattr(o, k)), 5) for k in PARAMETERS}
    world = World(
        name,
        dataclasses.replace(base, object=dataclasses.replace(base.object, **fitted)),
        Perturbation(),
        f"fitted to {len(probes)} executed pushes (final positions {best_cost * 1000:.1f} mm "
        "from the rig's on average)",
        {"object": fitted},
    )
    return Fit(world, best_cost, _cost(base, probes, observed), evaluations)


def world_toml(world: World) -> str:
    """The world as a file `--world` reads back."""
    lines = [f"name = {_toml(world.name)}", f"description = {_toml(world.description)}"]
    for table, keys in (world.overrides or {}).items():
        lines += ["", f"[{table}]", *(f"{k} = {_toml(v)}" for k, v in keys.items())]
    return "\n".join(lines) + "\n"


def _toml(value: object) -> str:
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return repr(value)
