"""Manufacturable wires as the toolstudio variant's search space: straight pieces and bends.

A `Chain` is a wire as a bender makes it: a heading at the mount, then straight pieces with a
signed bend between each two. Every chain this module returns is a bend plan that breaks none of
fabrication's rules (`fabricate.rules.BendPlan.violations`: straights of at least `min_straight`
between the arcs, bends between `min_bend_angle` and `max_bend_angle`, developed length within
`max_length`, inside the tool frame, not crossing itself), and its wire is that plan *bent*:
arcs of the bend radius, not sharp corners. So the wire the check executes is the wire
`toolstudio fabricate` writes and a person bends, corner for corner (the same `sha256`), and
fabrication never has to repair an answer.
The optimiser changes chains by mutation (jitter, add a bend, remove a bend) rather than by image
gradients, which is what keeps the tool one connected stroke.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from toolstudio.config import RigConfig
from toolstudio.fabricate.rules import BendPlan, BendRules
from toolstudio.wire import Wire, WireError, pick, turtle

MAX_PIECES = 6  # at most 5 bends: more is hard to bend by hand and rarely helps a push
MIN_LENGTH = 0.06  # [m] shorter tools barely leave the link


@dataclass(frozen=True)
class Chain:
    heading: float  # [rad] of the first piece, CCW from the tool frame's +y_t
    lengths: tuple[float, ...]  # [m] straight pieces from the mount
    turns: tuple[float, ...]  # [rad] signed bends between pieces (len(lengths) − 1)

    @property
    def length(self) -> float:
        return float(sum(self.lengths))

    def points(self) -> NDArray[np.float64]:
        """The corner points, rounded to the µm wire.json keeps: the plan read back from a file
        is then this very plan, and its bent shape the same floats."""
        return np.round(turtle(self.lengths, self.turns, self.heading), 6)

    def plan(self, rig: RigConfig) -> BendPlan:
        """The bend plan for `rig`, made once per chain and rig: `fits` judges it, then the
        member made of the chain bends, rasterises and checks the same plan (one fillet)."""
        cached = self.__dict__.get("_plan")
        if cached is not None and cached[0] is rig:
            return cached[1]
        plan = BendPlan(self.points(), BendRules.from_rig(rig))
        object.__setattr__(self, "_plan", (rig, plan))  # a cache, outside eq / hash
        return plan

    def __getstate__(self) -> dict:
        """Pickled without the cached plan (a worker rebuilds it for its own rig)."""
        return {k: v for k, v in self.__dict__.items() if k != "_plan"}

    def wire(self, rig: RigConfig, family: str = "chain") -> Wire:
        """The bent wire (arcs at the bends) that executes, rasterises and is fabricated."""
        return self.plan(rig).wire(family)


def chain_from_wire(wire: Wire, rig: RigConfig, tolerance: float = 0.002) -> Chain:
    """The chain closest to a polyline: corners by Douglas–Peucker, then the rules enforced."""
    pts = np.asarray(wire.points, dtype=np.float64)
    approx = cv2.approxPolyDP(pts.astype(np.float32).reshape(-1, 1, 2), tolerance, False)
    v = approx.reshape(-1, 2).astype(np.float64).tolist()
    v[0] = [0.0, 0.0]  # starts at the mount
    # A few corners: Python floats, numpy's own arithmetic (np.diff, np.linalg.norm) op for op.
    seg = [(b[0] - a[0], b[1] - a[1]) for a, b in itertools.pairwise(v)]
    lengths = [math.sqrt(dx * dx + dy * dy) for dx, dy in seg]
    kept = [k for k, length in enumerate(lengths) if length > 1e-6]
    if not kept:
        raise WireError("cannot make a chain of a wire with no length")
    headings = np.arctan2([-seg[k][0] for k in kept], [seg[k][1] for k in kept])
    turns = _wrapped(np.diff(headings)).tolist()
    piece_lengths = tuple(lengths[k] for k in kept)
    return repair(Chain(float(headings[0]), piece_lengths, tuple(turns)), rig)


def repair(chain: Chain, rig: RigConfig) -> Chain:
    """Drop bends a hand cannot make, merge short pieces, clip bends and total length to the
    rules; `fits` then judges the frame, crossings and what a repair could not mend."""
    tc = rig.tool
    rules = BendRules.from_rig(rig)
    lengths = list(chain.lengths)
    turns = [_clip(a, -tc.max_bend_angle, tc.max_bend_angle) for a in chain.turns]
    for k in reversed(range(len(turns))):  # a bend under min_bend_angle is not bent at all
        if abs(turns[k]) < rules.min_bend_angle:
            lengths[k] += lengths.pop(k + 1)
            del turns[k]
    while len(lengths) > MAX_PIECES:  # drop the smallest bend
        k = int(np.argmin(np.abs(turns)))
        lengths[k] += lengths[k + 1]
        del lengths[k + 1]
        del turns[k]
    # merge pieces too short for their straight between the arcs into a neighbour
    r, straight = rules.centre_radius, rules.min_straight
    tangents = [r * math.tan(abs(a) / 2) for a in turns]  # of each bend's arc, kept with turns
    i = 0
    while len(lengths) > 1 and i < len(lengths):
        if lengths[i] < _piece_minimum(tangents, i, straight) and len(lengths) > 1:
            j = i - 1 if i > 0 else i  # bend index to drop
            if i > 0:
                lengths[i - 1] += lengths[i]
            else:
                lengths[1] += lengths[0]
            del lengths[i]
            del turns[j]
            del tangents[j]
            i = max(i - 1, 0)
        else:
            i += 1
    minima = [_piece_minimum(tangents, k, straight) for k in range(len(lengths))]
    lengths = [max(v, m) for v, m in zip(lengths, minima, strict=True)]
    total = sum(lengths)
    lo, hi = MIN_LENGTH, tc.max_length
    if total > hi or total < lo:
        scale = min(max(total, lo), hi) / total
        lengths = [max(v * scale, m) for v, m in zip(lengths, minima, strict=True)]
    heading = float(_wrapped(chain.heading))
    return Chain(heading, tuple(float(v) for v in lengths), tuple(turns))


def _wrapped(angle: ArrayLike) -> NDArray[np.float64]:
    """`np.angle(np.exp(1j * angle))`, the angle in (−π, π]: `np.angle` is that `arctan2`
    of a complex number's imaginary and real parts, less its checks (≈2 µs a call)."""
    e = np.exp(1j * np.asarray(angle))
    return np.arctan2(e.imag, e.real)


def _clip(a: float, lo: float, hi: float) -> float:
    """`float(np.clip(a, lo, hi))` of one float, without numpy's per-call cost: NaN stays
    NaN, and a tie gives the bound (numpy's `a > lo ? a : lo`, then `a < hi ? a : hi`)."""
    if a != a:
        return float(a)
    a = a if a > lo else lo
    return float(a if a < hi else hi)


def _piece_minimum(tangents: list[float], k: int, min_straight: float) -> float:
    """Corner-to-corner length piece k needs: `min_straight` plus the arcs' tangents at its ends
    (+1 µm, so rounding the corners to the µm never takes it below)."""
    ends: float = 0  # from the int 0, as `sum` adds, without a generator's cost (7 calls a repair)
    if 0 < k <= len(tangents):
        ends = ends + tangents[k - 1]
    if k < len(tangents):
        ends = ends + tangents[k]
    return min_straight + ends + 2e-6


def fits(chain: Chain, rig: RigConfig) -> bool:
    """A bend plan that breaks no rule of fabrication's and a wire inside the tool frame.

    `BendPlan.obeys`, stopping at the first rule broken: its `mount` and `outside` rules are
    `Wire.check_fits`'s (on the bent wire, whose first point is the first corner), and a wire
    outside them or not finite breaks them, so the bent wire needs no `Wire` made to be judged.
    """
    try:
        plan = chain.plan(rig)
    except ValueError:
        return False
    return plan.obeys()


def mutate(chain: Chain, rng: np.random.Generator, rig: RigConfig, tries: int = 20) -> Chain:
    """A nearby rule-abiding chain: jitter, or add / remove a bend; the parent if none fits."""
    tc = rig.tool
    for _ in range(tries):
        lengths, turns = list(chain.lengths), list(chain.turns)
        heading = chain.heading
        op = rng.random()
        if op < 0.15 and len(lengths) < MAX_PIECES:  # add a bend inside a random piece
            k = int(rng.integers(len(lengths)))
            f = rng.uniform(0.25, 0.75)
            a, b = lengths[k] * f, lengths[k] * (1 - f)
            lengths[k : k + 1] = [a, b]
            turns.insert(k, float(rng.normal(0.0, 0.9)))
        elif op < 0.25 and len(lengths) > 1:  # remove a bend
            k = int(rng.integers(len(turns)))
            lengths[k] += lengths[k + 1]
            del lengths[k + 1]
            del turns[k]
        else:  # jitter everything a little
            heading, turns, lengths = _jitter(rng, heading, turns, lengths)
        child = repair(Chain(heading, tuple(lengths), tuple(turns)), rig)
        if child.length <= tc.max_length + 1e-9 and fits(child, rig):
            return child
    return chain


def _jitter(
    rng: np.random.Generator, heading: float, turns: list[float], lengths: list[float]
) -> tuple[float, list[float], list[float]]:
    """Every angle and length moved a little, at one of two scales. One draw of n normals is n
    draws of one, in order (numpy's same loop), so each list takes a single draw."""
    scale = pick(rng, (0.3, 1.0))
    heading += float(rng.normal(0.0, 0.15 * scale))
    steps = rng.normal(0.0, 0.3 * scale, len(turns)).tolist()
    stretch = np.exp(rng.normal(0.0, 0.15 * scale, len(lengths))).tolist()
    return (
        heading,
        [t + d for t, d in zip(turns, steps, strict=True)],
        [v * f for v, f in zip(lengths, stretch, strict=True)],
    )


def random_chain(rng: np.random.Generator, rig: RigConfig) -> Chain:
    """A chain from the project's random tool families (`toolstudio.wire.random_wire`)."""
    from toolstudio.wire import random_wire

    for _ in range(50):
        chain = chain_from_wire(random_wire(rng, rig), rig)
        if fits(chain, rig):
            return chain
    raise WireError("could not draw a random chain that fits the tool frame")
