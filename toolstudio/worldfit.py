"""Fit the simulator to the rig: a world file from a few executed pushes of known wires.

A person's rig is not the simulator, and a verdict judged in the wrong world overstates what
the rig will do. `toolstudio fit-world` executes up to 20 pushes of three known wires (a
straight, an L and a hook, whose moves the nominal simulator shows to move the object 2–20 cm)
on the rig, and searches the simulator's parameters that make the same pushes end where the
rig's did: the object's table and contact friction, its size (a disc's diameter, a square's
side: the person says which shape, not what size) and the play of the arm's gears (the mass
barely changes a quasi-static push, so it is not fitted). The search is a grid, then CMA-ES;
the cost is the mean distance [m] between simulated and observed final positions. The answer
is a world file (`toolstudio.world`) that `optimize --world` then uses for its check, closed
loop and confirmation; the rest of its `[errors]` stays the robust trial model, for what the
fit does not capture. The servos' tracking error, drawn afresh at each push, is read off the
residual the fit leaves (`fit_tracking`)."""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cma
import numpy as np
from numpy.typing import NDArray

from toolstudio.config import RigConfig
from toolstudio.execute import Perturbation, run_trial
from toolstudio.fabricate.rules import BendPlan, BendRules
from toolstudio.rig.backends import simulator
from toolstudio.rig.base import Rig, RigErrors
from toolstudio.rig.sim import SimRig
from toolstudio.wire import Wire
from toolstudio.world import World

MAX_PROBES = 20
LOST = 0.2  # [m] the cost of a push that lost the object in one world and not the other


@dataclass(frozen=True)
class Parameter:
    """One fitted parameter, searched on u ∈ [0, 1] (the grid spans it, CMA-ES stays in it).

    An object parameter is a factor of the rig's value, geometric between `low` and `high`
    (frictions and sizes are relative); an error is the value itself, linear (a backlash of 0
    is the simulator's, and no factor of 0 reaches 2°)."""

    name: str
    table: str  # "object": a factor of the rig's object key; "errors": a `Perturbation` field
    low: float
    high: float
    grid: int  # values on the search's grid (≥ 2)

    def value(self, u: float) -> float:
        if self.table == "object":
            return self.low * (self.high / self.low) ** u
        return self.low + (self.high - self.low) * u


REFINE = 150  # replays of the probe set CMA-ES spends after the grid
REFINE_SIGMA = 0.12  # its first step on u (a grid of 4 is 0.33 apart)
SIZE = {"circle": "diameter", "square": "side"}  # the fitted size key of each object shape


def parameters(shape: str) -> tuple[Parameter, ...]:
    """What `fit_world` fits on a rig whose object has `shape`: the object's frictions and size
    (a disc's diameter, a square's side), and the gears' play (fewer values: it shifts every
    push's end alike)."""
    return (
        Parameter("table_mu", "object", 0.25, 2.5, 4),
        Parameter("contact_mu", "object", 0.25, 2.5, 4),
        Parameter(SIZE[shape], "object", 0.8, 1.25, 4),
        Parameter("backlash_deg", "errors", 0.0, 4.0, 3),
    )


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
    fitted: dict[str, float]  # parameter → fitted value (object keys, and `backlash_deg`)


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
    simulator (a push that misses the object says nothing of its friction). Every sweep turns
    joint 1 back from where staging (from home) took it, so the gears' play shows in it."""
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


def stand_in(world: World, probes: list[Probe], seed: int = 0) -> NDArray[np.float64]:
    """What a shifted world standing in for a rig observes of the probes: its rig and engine,
    its gears' play and camera (the same in every push), and its servos' tracking error drawn
    afresh at each push's θ_end (a real arm's servos stop within their tolerance each time)."""
    rng = np.random.default_rng([seed, 0x57A9D])
    lo, hi = np.asarray(world.rig.arm.theta_min), np.asarray(world.rig.arm.theta_max)
    off = np.radians(world.perturbation.tracking_deg) * rng.uniform(-1, 1, (len(probes), 2))
    ends = [np.clip(np.add(p.theta_end, d), lo, hi) for p, d in zip(probes, off, strict=True)]
    tracked = [
        dataclasses.replace(p, theta_end=(float(e[0]), float(e[1])))
        for p, e in zip(probes, ends, strict=True)
    ]
    rig = simulator(world.rig, World.engine_of(world))
    try:
        rig.set_errors(world.perturbation.rig_errors())
        return replay(rig, tracked)
    finally:
        rig.close()


def _cost(rig: RigConfig, backlash_deg: float, probes: list[Probe], observed: NDArray) -> float:
    sim = SimRig(rig)
    sim.set_errors(RigErrors(backlash=math.radians(backlash_deg)))
    return _distance(replay(sim, probes), observed)


def _distance(simulated: NDArray, observed: NDArray) -> float:
    """The mean distance [m] of two sets of final positions (a push lost in one only: `LOST`)."""
    d = np.linalg.norm(simulated - observed, axis=1)
    both_lost = np.isnan(simulated).any(axis=1) & np.isnan(observed).any(axis=1)
    return float(np.mean(np.where(both_lost, 0.0, np.nan_to_num(d, nan=LOST))))


def _rig_of(base: RigConfig, params: tuple[Parameter, ...], u: dict[str, float]) -> RigConfig:
    o = base.object
    changed = {
        p.name: getattr(o, p.name) * p.value(u[p.name]) for p in params if p.table == "object"
    }
    return dataclasses.replace(base, object=dataclasses.replace(o, **changed))


def _search(
    cost: Callable[[dict[str, float]], float],
    params: tuple[Parameter, ...],
    grid: int | None,
    refine: int,
) -> tuple[dict[str, float], float]:
    """A grid over every parameter (at most `grid` values each; None: theirs), then CMA-ES on u
    from the grid's best for `refine` more replays. Why CMA and not coordinate steps: the cost
    is a sum of contact pushes, flat in places and jumpy in others, and the play trades off
    against the size and the table friction (measured: coordinate steps stopped at 1.7 mm where
    the truth scores 1.3 on `big-object`, with a 45.6 mm object and 0.75° of play; CMA 1.3 mm,
    47.0 mm and 0.1°)."""
    counts = {p.name: min(grid or p.grid, p.grid) for p in params}
    best, best_cost = {p.name: 0.0 for p in params}, math.inf
    for values in itertools.product(*(np.linspace(0.0, 1.0, counts[p.name]) for p in params)):
        u = {p.name: float(v) for p, v in zip(params, values, strict=True)}
        c = cost(u)
        if c < best_cost:
            best, best_cost = u, c
    if refine <= 0:
        return best, best_cost
    names = [p.name for p in params]
    options = {"bounds": [0.0, 1.0], "seed": 0xF17, "verbose": -9, "maxfevals": refine}
    es = cma.CMAEvolutionStrategy([best[k] for k in names], REFINE_SIGMA, options)
    while not es.stop():
        xs = es.ask()
        scores = []
        for x in xs:
            u = dict(zip(names, map(float, x), strict=True))
            scores.append(cost(u))
            if scores[-1] < best_cost:
                best, best_cost = u, scores[-1]
        es.tell(xs, scores)
    return best, best_cost


def fit_world(
    base: RigConfig,
    probes: list[Probe],
    observed: NDArray,
    name: str = "fitted",
    grid: int | None = None,
    refine: int = REFINE,
) -> Fit:
    """The object's frictions and size (`base`'s shape: a disc's diameter, a square's side) and
    the gears' play that make the simulator's pushes end where the rig's did (`_search`;
    at most `grid` values per parameter, None: theirs; `refine` replays after the grid)."""
    observed = np.asarray(observed, dtype=float)
    params = parameters(base.object.shape)
    evaluations = 0

    def cost(u: dict[str, float]) -> float:
        nonlocal evaluations
        evaluations += 1
        backlash = next(p.value(u[p.name]) for p in params if p.name == "backlash_deg")
        return _cost(_rig_of(base, params, u), backlash, probes, observed)

    best, best_cost = _search(cost, params, grid, refine)
    o = _rig_of(base, params, best).object
    fitted_object: dict[str, Any] = {
        p.name: round(float(getattr(o, p.name)), 5) for p in params if p.table == "object"
    }
    if base.object.shape != "circle":
        fitted_object = {"shape": base.object.shape, **fitted_object}
    backlash = round(next(p.value(best[p.name]) for p in params if p.table == "errors"), 2)
    world = World(
        name,
        dataclasses.replace(base, object=dataclasses.replace(base.object, **fitted_object)),
        Perturbation(backlash_deg=backlash),
        f"fitted to {len(probes)} executed pushes (final positions {best_cost * 1000:.1f} mm "
        "from the rig's on average)",
        {"object": fitted_object},
    )
    tracking = round(fit_tracking(world, probes, observed), 2)
    world = _with_tracking(world, tracking)
    fitted = {k: v for k, v in fitted_object.items() if k != "shape"}
    fitted |= {"backlash_deg": backlash, "tracking_deg": tracking}
    return Fit(world, best_cost, _cost(base, 0.0, probes, observed), evaluations, fitted)


TRACKING_DEG = (0.25, 0.5, 1.0, 1.5, 2.0, 3.0)  # the tracking errors `fit_tracking` tries [°]
TRACKING_DRAWS = 3  # stand-in draws of the probes per tried error


def fit_tracking(world: World, probes: list[Probe], observed: NDArray) -> float:
    """The servos' tracking error [°] whose scatter explains what `world` (the fit, noise-free)
    leaves of the rig's pushes. The error is drawn afresh at each push, so the mean distance
    cannot fit it (a noise-free simulator is its best match); instead its size is read off
    the residual: `world` with a tracking error t scatters its own pushes by a distance that
    grows with t (measured, 12 pushes: 1.1 mm at 0.5°, 3.4 mm at 1.5°), and the t whose
    scatter equals the residual is the estimate (interpolated; the fit's own misfit counts as
    scatter, so it errs high). Measured: 1.36° for sloppy-arm (1.5), 0.44° and 0.38° for
    slippery and heavy (0.5)."""
    clean = stand_in(_with_tracking(world, 0.0), probes)
    residual = _distance(clean, np.asarray(observed, dtype=float))
    scatter = [0.0]
    for t in TRACKING_DEG:
        noisy = _with_tracking(world, t)
        draws = [_distance(stand_in(noisy, probes, s), clean) for s in range(1, TRACKING_DRAWS + 1)]
        scatter.append(max(scatter[-1], float(np.mean(draws))))  # monotone, for interp
    return float(np.interp(residual, scatter, (0.0, *TRACKING_DEG)))


def _with_tracking(world: World, tracking_deg: float) -> World:
    p = dataclasses.replace(world.perturbation, tracking_deg=tracking_deg)
    return dataclasses.replace(world, perturbation=p)


def with_shape(rig: RigConfig, shape: str) -> RigConfig:
    """`rig` with an object of `shape`: a person knows their object's shape, not its size, so a
    square starts at the side of the disc's diameter and the fit finds its side."""
    o = rig.object
    if shape == o.shape:
        return rig
    side = o.diameter if shape == "square" else o.side
    return dataclasses.replace(rig, object=dataclasses.replace(o, shape=shape, side=side))


def true_value(world: World, key: str) -> float:
    """A stand-in world's true value of a fitted parameter (`Fit.fitted`'s keys)."""
    if key in ("backlash_deg", "tracking_deg"):
        return float(getattr(world.perturbation, key))
    return float(getattr(world.rig.object, key))


def world_toml(world: World) -> str:
    """The world as a file `--world` reads back."""
    lines = [f"name = {_toml(world.name)}", f"description = {_toml(world.description)}"]
    tables = dict(world.overrides or {})
    p = world.perturbation
    errors = {"backlash_deg": p.backlash_deg} if p.backlash_deg else {}  # the fitted ones; the
    if p.tracking_deg != Perturbation().tracking_deg:  # rest stays the robust trial model
        errors["tracking_deg"] = p.tracking_deg
    if errors:
        tables["errors"] = errors
    for table, keys in tables.items():
        lines += ["", f"[{table}]", *(f"{k} = {_toml(v)}" for k, v in keys.items())]
    return "\n".join(lines) + "\n"


def _toml(value: object) -> str:
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return repr(value)
