"""Conflicts between two timed plans: the same cell at overlapping times, or a swap of two cells.

A plan's ``cells``/``times`` (fleet clock) say that the fish occupies
``cells[k]`` from ``times[k]`` to ``times[k+1]``; the last cell (its goal, or
where it holds) from its time on, for good, or until its ``until`` (a
committed part, `companion.fleet.committed`). Widened by a margin m, each is a
reservation ``(cell, times[k] - m, times[k+1] + m)`` (`occupancy`). A plan that
is not moving (no_path, holding, reached) holds every one of its cells for
good: the cells round the point where its fish stopped, which can be anywhere
in its cell (a reader that holds only the last cell for good sees the others
held for an instant: nothing is lost).

`first_conflict` is the earliest of every pair of reservations of two plans in
one cell that overlap in time, and of every step of one plan from c1 to c2
while the other steps from c2 to c1 in an overlapping interval. It is compiled
(keeping the interpreter lock for its microseconds, as `companion.rays` says):
every fish checks its plan against each plan it hears and against all of them
every 2 s, 63 others with 64 fish.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from companion.bus import Plan
from companion.grid import Cell
from companion.planner import Reservations

NONE, VERTEX, SWAP = 0, 1, 2


@dataclass(frozen=True)
class Conflict:
    kind: str  # "vertex" or "swap"
    cell: Cell
    t: float
    other: int

    def __str__(self) -> str:
        return f"{self.kind} conflict with fish {self.other} at {list(self.cell)} t={self.t:.1f}"


def track_arrays(plan: Plan) -> tuple[np.ndarray, np.ndarray]:
    """A plan's cells, as an (n, 2) integer array, and its times: made once per plan and kept on it, as
    every fish checks its plan against each plan it hears and again every few seconds. (Not with
    functools.cached_property, which up to Python 3.11 takes one lock for every plan: 64 fish's threads
    queued on it. Two threads that make them at once make the same arrays.)"""
    arrays = plan.__dict__.get("_track_arrays")
    if arrays is None:
        arrays = (np.asarray(plan.cells, np.int64).reshape(-1, 2), np.asarray(plan.times, float))
        object.__setattr__(plan, "_track_arrays", arrays)
    return arrays


def track_keys(plan: Plan) -> np.ndarray:
    """One integer per cell of the plan, equal for equal cells (rows and columns within +-2**31); kept on
    the plan, as its `track_arrays`."""
    keys = plan.__dict__.get("_track_keys")
    if keys is None:
        cells = track_arrays(plan)[0]
        keys = cells[:, 0] * (1 << 32) + cells[:, 1]
        object.__setattr__(plan, "_track_keys", keys)
    return keys


def sliced(plan: Plan, start: int, stop: int | None = None, **changes) -> Plan:
    """``plan`` with only its entries ``[start:stop]``, and ``changes``; its `track_arrays` are views of the
    plan's (a fish checks the rest of its plan, or another's committed part, at every plan it hears)."""
    part = dataclasses.replace(plan, cells=plan.cells[start:stop], times=plan.times[start:stop], **changes)
    arrays, keys = plan.__dict__.get("_track_arrays"), plan.__dict__.get("_track_keys")
    if arrays is not None:
        object.__setattr__(part, "_track_arrays", (arrays[0][start:stop], arrays[1][start:stop]))
    if keys is not None:
        object.__setattr__(part, "_track_keys", keys[start:stop])
    return part


def occupancy(plan: Plan, margin_s: float) -> Reservations:
    """The widened occupancy intervals of a plan (see module docstring), by its ``slack_s`` too."""
    cells, times = track_arrays(plan)
    margin_s += plan.slack_s
    if plan.moving:
        t_out = np.append(times[1:], math.inf if plan.until is None else plan.until)
    else:
        t_out = np.full(len(times), math.inf)
    return Reservations(cells, times - margin_s, t_out + margin_s)


def first_conflict(mine: Plan, other: Plan, margin_s: float) -> Conflict | None:
    """The earliest conflict between two timed plans (of equal times, the first vertex conflict along
    ``mine``, then the first swap), or None; ``other`` widened by ``margin_s``."""
    return _conflict(mine, other, margin_s, vertex=True)


def first_swap(mine: Plan, other: Plan) -> Conflict | None:
    """The earliest of ``mine``'s steps c1 -> c2 while ``other`` steps c2 -> c1 over an overlapping interval."""
    return _conflict(mine, other, 0.0, vertex=False)


def _conflict(mine: Plan, other: Plan, margin_s: float, vertex: bool) -> Conflict | None:
    (cells, ta), tb = track_arrays(mine), track_arrays(other)[1]
    kind, i, t = _earliest(track_keys(mine), ta, mine.moving, _until(mine), mine.slack_s,
                           track_keys(other), tb, other.moving, _until(other), margin_s + other.slack_s, vertex)
    if kind == NONE:
        return None
    return Conflict("vertex" if kind == VERTEX else "swap", (int(cells[i, 0]), int(cells[i, 1])), t, other.fish)


def warm_up() -> None:
    """Compile `first_conflict`'s kernel, or load it from numba's cache, now rather than at the first check."""
    keys, times = np.zeros(2, np.int64), np.array([0.0, 1.0])
    _earliest(keys, times, True, math.inf, 0.0, keys, times, True, math.inf, 0.0, True)


def _until(plan: Plan) -> float:
    return math.inf if plan.until is None else plan.until


@njit(cache=True)
def _earliest(ka, ta, a_moving, a_until, a_margin, kb, tb, b_moving, b_until, b_margin, vertex):
    """(kind, index along a, time) of the earliest conflict of a with b (kind `NONE`: none)."""
    na, nb = len(ka), len(kb)
    order = np.argsort(kb, kind="mergesort")  # stable: of b's entries in one cell, the first first
    sorted_kb = kb[order]
    best_kind, best_i, best_t = NONE, -1, math.inf
    if vertex:
        for i in range(na):
            lo = np.searchsorted(sorted_kb, ka[i], side="left")
            hi = np.searchsorted(sorted_kb, ka[i], side="right")
            if lo == hi:
                continue
            a_lo = ta[i] - a_margin
            a_hi = (((ta[i + 1] if i + 1 < na else a_until) + a_margin) if a_moving else math.inf)
            for q in range(lo, hi):
                j = order[q]
                b_lo = tb[j] - b_margin
                b_hi = (((tb[j + 1] if j + 1 < nb else b_until) + b_margin) if b_moving else math.inf)
                if a_lo <= b_hi and b_lo <= a_hi:
                    t = max(a_lo, b_lo)
                    if t < best_t:
                        best_kind, best_i, best_t = VERTEX, i, t
    if a_moving and b_moving and na >= 2 and nb >= 2:
        swap_i, swap_t = -1, math.inf
        for i in range(na - 1):
            if ka[i] == ka[i + 1]:
                continue  # a wait swaps with nobody
            # b steps from a's next cell (k) to a's cell (k + 1)
            lo = np.searchsorted(sorted_kb, ka[i + 1], side="left")
            hi = np.searchsorted(sorted_kb, ka[i + 1], side="right")
            for q in range(lo, hi):
                k = order[q]
                if k + 1 < nb and kb[k + 1] == ka[i] and ta[i] <= tb[k + 1] and tb[k] <= ta[i + 1]:
                    t = max(ta[i], tb[k])
                    if t < swap_t:
                        swap_i, swap_t = i, t
        if swap_i >= 0 and swap_t < best_t:
            best_kind, best_i, best_t = SWAP, swap_i, swap_t
    return best_kind, best_i, best_t
