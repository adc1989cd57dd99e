"""The adaptive ant colony of Cai & Deng, compiled with numba: the ant walk and the pheromone update.

Notation of the paper (symbols as printed):

* transition rule, ant k at cell i choosing the next cell j::

      p_ij^k = tau_ij^alpha * eta_ij^beta / sum_{s in allowed_k} tau_is^alpha * eta_is^beta

  ``allowed_k``: the legal neighbours of i (free, on the grid, no corner cut)
  that are not on ant k's tabu list (the cells it has visited) and, in the
  space-time mode, not reserved by another fish when the ant would be there.
* pheromone update after every cycle, on directed edges (i, j)::

      tau_ij <- (1 - rho) * tau_ij + sum_k dtau_ij^k,   dtau_ij^k = Q / L_k on the edges ant k used

* adaptive part: the best-so-far solution is kept and reinforced every cycle
  (an elitist deposit Q / L_best on its edges); when the best has not improved
  for ``stall`` cycles, ``rho <- max(0.95 rho, rho_min)``. The printed formula
  (4) is garbled ("on a barrier"); this reading of it is the rule. Basic
  ACO is this same code with the adaptive rule off (constant rho, no elitist
  deposit); both return the best solution found.

The kernels release the GIL (``nogil``): a companion planning for one fish
keeps its MAVLink links and the other fish's threads running meanwhile.

Dead ends: an ant whose allowed set is empty steps back to the previous cell of
its path (the dead cell stays on its tabu list), so every walk ends at the goal
or back at the start, in at most twice the number of cells; an ant that fails
is discarded for the cycle.

Time (space-time mode): the ant carries a clock, ``t += step_length * spc``
(seconds per cell unit). A step into cell j is allowed only when j is free of
reservations over ``[t_leave, t_enter + sqrt(2) * spc]`` (forever, for the
goal, where the fish stays); a diagonal step also needs its two side cells free
while it is under way, ``[t_leave, t_enter]``: the fish passes their shared
corner, and the fleet publishes those cells as swept (`companion.track`). When
no step is allowed and a neighbour is held only by a reservation, the ant waits ``wait_s`` in its cell (if the cell stays
free), so a fish can let another pass. A wait costs its time in L_k.

Wandering ants (space-time mode): the dead-end rule lets an ant shut in by
reservations visit every cell it can reach before it is back at the start,
thousands of steps on 64 x 64, where a walk to the goal takes a hundred. On a
ring of 64 crossing fish most of the planning time went on those ants, and the
time per route grew with the fleet. So an ant is dropped once its steps
(moves, backtracks and waits) pass `WALK_CAP_FACTOR` times the obstacle-aware
shortest distance from the start, plus the waits it may make: a walk that long
is no contender for the best, and it deposited next to nothing (Q / L_k).

Giving up: until an ant reaches the goal nothing is deposited and evaporation
scales every trail alike, so each cycle is the same random draw as the first;
after `GIVE_UP_CYCLES` of them without one the colony stops with no path. Where
the other fish's reservations close the way, the whole run of failed walks
(each up to the cells and the waits it may make) took a 64-fish companion up to
half a minute, during which the fish swam its old plan unwatched.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

GIVE_UP_CYCLES = 10  # cycles in a row, from the first, without an ant at the goal (see the module docstring)
WALK_CAP_FACTOR = 4  # space-time mode: an ant is dropped after this many times the shortest distance in steps,
WALK_CAP_SLACK = 16  # plus the waits it may make and these (see the module docstring)
NO_WALK_CAP = 1 << 62

from companion.planner.astar import step_ok

SQRT2 = math.sqrt(2.0)


@njit(cache=True, nogil=True)
def interval_free(res_ptr, res_lo, res_hi, cell, t_a, t_b):
    """Whether no reservation of ``cell`` overlaps [t_a, t_b] (`Reservations.csr`).

    A cell's intervals are sorted by start, and ``res_hi[i]`` is the latest end
    of the cell's intervals up to i. An interval overlaps iff it starts by t_b
    and ends from t_a on, so with j the last one starting by t_b (a binary
    search) some overlaps iff ``res_hi[j] >= t_a``: O(log n) in the intervals
    of the cell, which in the middle of a crossing fleet are dozens.
    """
    lo, hi = res_ptr[cell], res_ptr[cell + 1]
    while lo < hi:  # the first interval starting after t_b
        mid = (lo + hi) // 2
        if res_lo[mid] <= t_b:
            lo = mid + 1
        else:
            hi = mid
    return lo == res_ptr[cell] or res_hi[lo - 1] < t_a


@njit(cache=True, nogil=True)
def running_max(ptr, hi):
    """In place: ``hi[k]`` becomes the latest end of its cell's intervals up to k."""
    for cell in range(ptr.shape[0] - 1):
        for i in range(ptr[cell] + 1, ptr[cell + 1]):
            hi[i] = max(hi[i], hi[i - 1])


@njit(cache=True, nogil=True)
def _corners_free(res_ptr, res_lo, res_hi, cur, nxt, cols, t_a, t_b):
    """A diagonal step cur -> nxt passes the corner it shares with the two side cells: both free over [t_a, t_b]."""
    r0, c0 = cur // cols, cur % cols
    r1, c1 = nxt // cols, nxt % cols
    return interval_free(res_ptr, res_lo, res_hi, r0 * cols + c1, t_a, t_b) and interval_free(
        res_ptr, res_lo, res_hi, r1 * cols + c0, t_a, t_b)


@njit(cache=True, nogil=True, error_model="numpy")
def _ant_walk(
    nbr, cols, move_len, start, goal, eta_b, tau, alpha,
    visited, stamp, path, times, weights, res_ptr, res_lo, res_hi, t0, spc, wait_s, max_waits, max_steps,
):
    """One ant from start to goal. Fills ``path``/``times``; returns (n_cells, L_k), or (0, inf)
    when it is back at the start or has taken ``max_steps`` steps without reaching the goal.

    ``nbr[i, k]`` is the cell reached from i by move k, or -1 where the step is illegal.
    """
    n_moves = nbr.shape[1]
    timed = res_lo.shape[0] > 0
    path[0] = start
    times[0] = t0
    visited[start] = stamp
    n = 1
    waits = 0
    cost = 0.0
    steps = 0
    while path[n - 1] != goal:
        steps += 1
        if steps > max_steps:
            return 0, np.inf
        cur = path[n - 1]
        t = times[n - 1]
        total = 0.0
        held = False
        for k in range(n_moves):
            weights[k] = 0.0
            nxt = nbr[cur, k]
            if nxt < 0 or visited[nxt] == stamp or eta_b[cur, k] <= 0.0:
                continue
            if timed:
                t_in = t + move_len[k] * spc
                t_out = np.inf if nxt == goal else t_in + SQRT2 * spc
                if not interval_free(res_ptr, res_lo, res_hi, nxt, t, t_out) or (
                        move_len[k] > 1.0
                        and not _corners_free(res_ptr, res_lo, res_hi, cur, nxt, cols, t, t_in)):
                    held = True
                    continue
            w = eta_b[cur, k]
            if alpha != 0.0:
                w *= tau[cur, k] if alpha == 1.0 else tau[cur, k] ** alpha
            weights[k] = w
            total += w
        if total <= 0.0:
            if held and waits < max_waits and interval_free(
                res_ptr, res_lo, res_hi, cur, t, t + wait_s + SQRT2 * spc
            ):
                # wait in place for the reservation ahead to pass
                path[n] = cur
                times[n] = t + wait_s
                cost += wait_s / spc
                waits += 1
                n += 1
                continue
            n -= 1  # dead end: step back; the dead cell stays tabu
            if n == 0:
                return 0, np.inf
            if path[n - 1] == path[n]:
                cost -= wait_s / spc
            else:
                cost -= _step_len(path[n - 1], path[n], cols)
            continue
        pick = np.random.random() * total
        k = 0
        while k < n_moves - 1 and (weights[k] <= 0.0 or pick > weights[k]):
            pick -= weights[k]
            k += 1
        while weights[k] <= 0.0:  # rounding pushed past the last allowed move
            k -= 1
        nxt = nbr[cur, k]
        visited[nxt] = stamp
        path[n] = nxt
        times[n] = t + move_len[k] * spc
        cost += move_len[k]
        n += 1
    return n, cost


@njit(cache=True, nogil=True)
def neighbour_table(blocked, move_arr):
    """nbr[i, k]: the flat cell reached from cell i by move k, or -1 where that step is illegal."""
    rows, cols = blocked.shape
    nbr = np.full((rows * cols, move_arr.shape[0]), -1, np.int64)
    for r in range(rows):
        for c in range(cols):
            if blocked[r, c]:
                continue
            for k in range(move_arr.shape[0]):
                if step_ok(blocked, rows, cols, r, c, move_arr[k, 0], move_arr[k, 1]):
                    nbr[r * cols + c, k] = (r + move_arr[k, 0]) * cols + c + move_arr[k, 1]
    return nbr


@njit(cache=True, nogil=True)
def _step_len(a, b, cols):
    if (a // cols != b // cols) and (a % cols != b % cols):
        return 1.4142135623730951
    return 1.0


@njit(cache=True, nogil=True)
def _move_index(a, b, cols, move_lookup):
    dr = b // cols - a // cols
    dc = b % cols - a % cols
    return move_lookup[(dr + 1) * 3 + (dc + 1)]


@njit(cache=True, nogil=True)
def _deposit(tau, path, n, amount, cols, move_lookup):
    """dtau_ij = amount on every edge (i, j) of the path (waits deposit nothing)."""
    for s in range(n - 1):
        a = path[s]
        b = path[s + 1]
        if a != b:
            tau[a, _move_index(a, b, cols, move_lookup)] += amount


@njit(cache=True, nogil=True, error_model="numpy")
def colony(
    blocked, move_arr, start, goal, eta_b, ants, iterations, alpha,
    rho0, rho_min, q, stall, adaptive, tau0, seed,
    res_ptr, res_lo, res_hi, t0, spc, wait_s, max_waits, max_steps, patience,
):
    """Run the colony for ``iterations`` cycles, or `GIVE_UP_CYCLES` when no ant reaches the goal in them,
    or, when ``patience`` > 0, until the best has not improved for that many cycles in a row.

    Returns (best_path, best_times, best_cost, history, best_iteration, rho_final);
    best_path is empty when no ant reached the goal; history has one entry per cycle run.
    """
    np.random.seed(seed)
    rows, cols = blocked.shape
    n_cells = rows * cols
    n_moves = move_arr.shape[0]
    move_len = np.empty(n_moves)
    move_lookup = np.full(9, -1, np.int64)
    for k in range(n_moves):
        move_len[k] = SQRT2 if move_arr[k, 0] != 0 and move_arr[k, 1] != 0 else 1.0
        move_lookup[(move_arr[k, 0] + 1) * 3 + (move_arr[k, 1] + 1)] = k
    cap = n_cells + max_waits + 1
    tau = np.full((n_cells, n_moves), tau0)
    nbr = neighbour_table(blocked, move_arr)
    visited = np.zeros(n_cells, np.int64)
    paths = np.empty((ants, cap), np.int64)
    times = np.empty((ants, cap))
    lens = np.zeros(ants, np.int64)
    costs = np.empty(ants)
    weights = np.zeros(n_moves)
    best_path = np.empty(0, np.int64)
    best_times = np.empty(0)
    best_cost = np.inf
    best_iter = -1
    history = np.full(iterations, np.inf)
    rho = rho0
    since_best = 0  # for the adaptive rule: reset when rho is lowered
    unchanged = 0  # cycles since the best last improved, for ``patience``
    stamp = 0
    cycles = iterations
    for it in range(iterations):
        improved = False
        for a in range(ants):
            stamp += 1
            lens[a], costs[a] = _ant_walk(
                nbr, cols, move_len, start, goal, eta_b, tau, alpha,
                visited, stamp, paths[a], times[a], weights, res_ptr, res_lo, res_hi, t0, spc, wait_s,
                max_waits, max_steps,
            )
            if lens[a] > 0 and costs[a] < best_cost - 1e-9:
                best_cost = costs[a]
                best_path = paths[a, : lens[a]].copy()
                best_times = times[a, : lens[a]].copy()
                best_iter = it
                improved = True
        history[it] = best_cost
        if best_path.shape[0] == 0 and it + 1 >= GIVE_UP_CYCLES:
            cycles = it + 1
            break
        unchanged = 0 if improved else unchanged + 1
        if patience > 0 and best_path.shape[0] > 0 and unchanged >= patience:
            cycles = it + 1
            break
        # tau_ij <- (1 - rho) tau_ij + sum_k Q / L_k
        tau *= 1.0 - rho
        for a in range(ants):
            if lens[a] > 0:
                _deposit(tau, paths[a], lens[a], q / max(costs[a], 1e-9), cols, move_lookup)
        if adaptive and best_path.shape[0] > 0:
            _deposit(tau, best_path, best_path.shape[0], q / max(best_cost, 1e-9), cols, move_lookup)
            since_best = 0 if improved else since_best + 1
            if since_best >= stall:
                rho = max(0.95 * rho, rho_min)
                since_best = 0
    return best_path, best_times, best_cost, history[:cycles], best_iter, rho


def heuristic_arrays(heuristic: str, blocked: np.ndarray, goal, dist_to_goal, move_arr, beta: float):
    """eta_ij^beta for every directed edge (i, k-th move), as an (n_cells, n_moves) array.

    * ``"goal"`` (what grid-ACO planners commonly use): ``eta_ij = 1 / (d(j, goal) + 1)``, with d the
      obstacle-aware shortest distance from j to the goal (`astar.cost_to_go`);
      cells that cannot reach the goal get eta = 0 and are never entered.
    * ``"progress"`` (shoal's default, measured in `companion.bench.planner`): ``eta_ij = 1 / (1 + l_ij + d(j, goal) - d(i, goal))``,
      the same distance field read as the excess cost of the step (0 on a
      step along a shortest path, so eta = 1 there). Unlike ``1 / (d + 1)``,
      whose neighbour ratios tend to 1 far from the goal (at d = 100 a step
      backwards weighs (101/102)^5 = 0.95 of a step forwards), it guides the
      ants equally at every distance.
    * ``"euclid"``: ``1 / (d + 1)`` with d the straight-line distance (most
      grid-ACO codes); dead ends are left to backtracking.
    * ``"paper"``: the paper's literal ``eta_ij = 1 / d_ij`` for adjacent cells
      (1 or 1/sqrt 2): nearly constant, the colony searches almost blind.
    """
    rows, cols = blocked.shape
    n = rows * cols
    step = np.where((move_arr[:, 0] != 0) & (move_arr[:, 1] != 0), SQRT2, 1.0)
    if heuristic == "paper":
        return np.ascontiguousarray(np.broadcast_to((1.0 / step) ** beta, (n, len(step))))
    rr, cc = np.divmod(np.arange(n), cols)
    if heuristic in ("goal", "progress"):
        d = dist_to_goal.ravel()
    elif heuristic == "euclid":
        d = np.hypot(rr - goal[0], cc - goal[1])
    else:
        raise ValueError(f"heuristic must be 'goal', 'progress', 'euclid' or 'paper', not {heuristic!r}")
    nr = rr[:, None] + move_arr[None, :, 0]
    nc = cc[:, None] + move_arr[None, :, 1]
    on = (nr >= 0) & (nr < rows) & (nc >= 0) & (nc < cols)
    dj = np.where(on, d[np.where(on, nr * cols + nc, 0)], np.inf)
    with np.errstate(invalid="ignore", divide="ignore"):
        if heuristic == "progress":
            eta = 1.0 / (1.0 + step[None, :] + dj - d[:, None])
        else:
            eta = 1.0 / (dj + 1.0)
    eta = np.where(np.isfinite(dj) & np.isfinite(eta), eta, 0.0)
    return np.ascontiguousarray(eta**beta)
