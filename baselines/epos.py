"""I-EPOS collective learning in NumPy, exact to the public Java EPOS when asked to be.

Each of N agents has P possible plans (vectors of length d, with a score). The agents sit on a
tree and select one plan each so that the sum of the selections (the global response) minimises a
global cost, optionally traded against fairness and local costs:
``(1 - alpha - beta) * G + alpha * U + beta * L``, with ``L`` the mean and ``U`` the population
standard deviation of the selected plans' local costs.

Tree: a complete k-ary heap in reverse agent order. Vertex (heap slot) ``r`` holds peer
``N - 1 - r``; the children of slot ``r`` are slots ``k r + 1 .. k r + k``. Peer ``p`` carries the
plans of agent ``mapping[p]`` (the identity, or a given mapping, shuffled ``shuffle`` times
for simulation 0; each later simulation reshuffles it once more).

Iteration 0 is a greedy bottom-up pass: every agent picks the plan minimising the cost of its
children's aggregate plus the plan. Iteration t >= 1, bottom-up: an inner node scores all 2^k ways
of keeping each child's previous subtree response or taking its new one, against the rest of the
previous global response, and keeps the best (preliminary approvals); then it picks its own plan
against the previous global response with its own and its children's contributions replaced.
The root's result is the new global response. Top-down, a node whose change its parent rejected
reverts itself and its whole subtree to the previous iteration, so the root's cost never increases.

The solver runs the tree level by level, all nodes of a level at once (chunked to bound memory);
only agents with exact ties fall back to a scalar scan (to draw their tie-breaks in order).

``java_compat=True`` reproduces the Java program (github.com/epournaras/EPOS, release 0.0.4)
exactly: Java's ``java.util.Random`` per agent for tie-breaking (seeded from ``Random(0)``), its
``Collections.shuffle`` for the initial ``shuffle`` passes and between simulations, its arithmetic
order, its goal scaling (the goal is always standardised for RSS), and its initial "previous
plan" (plan 0's local cost is subtracted once at iteration 0). The default mode keeps the
algorithm and uses NumPy's RNG, the documented goal scaling and no such offset.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .costs import GLOBAL_COSTS, LOCAL_COSTS, SCALINGS, GlobalCost
from .costs import local_costs as plan_local_costs
from .javarandom import JavaRandom, java_shuffle

__all__ = ["solve", "EposResult", "Tree"]

# Candidate cells (vertices x candidates x d) evaluated at once; bounds the solver's memory.
_CHUNK_ELEMENTS = 4_000_000


@dataclass(frozen=True)
class Tree:
    """The heap layout of a k-ary tree over N vertices (slots)."""

    n: int
    children: int

    @property
    def levels(self) -> list[np.ndarray]:
        """Slots per depth, root first."""
        out, start, width = [], 0, 1
        while start < self.n:
            out.append(np.arange(start, min(start + width, self.n)))
            start += width
            width *= self.children
        return out

    def child_slots(self, slots: np.ndarray) -> np.ndarray:
        """``(len(slots), k)`` child slots, -1 where missing."""
        k = self.children
        kids = slots[:, None] * k + 1 + np.arange(k)
        return np.where(kids < self.n, kids, -1)

    def parent(self, slots: np.ndarray) -> np.ndarray:
        return (slots - 1) // self.children

    def subtree_sizes(self) -> np.ndarray:
        size = np.ones(self.n, np.int64)
        for slot in range(self.n - 1, 0, -1):
            size[(slot - 1) // self.children] += size[slot]
        return size


@dataclass
class EposResult:
    """What I-EPOS selected and how the costs evolved.

    Arrays are per simulation ``s`` and iteration ``t``. ``selected`` is the final selection of the
    best simulation (lowest final combined cost; the first on a tie), indexed by agent.
    """

    selected: np.ndarray
    selections: np.ndarray  # (S, T, N) plan index per agent
    global_cost: np.ndarray  # (S, T)
    local_cost: np.ndarray  # (S, T) mean local cost of the selected plans
    unfairness: np.ndarray  # (S, T) population std of the selected plans' local costs
    complex_cost: np.ndarray  # (S, T) (1 - alpha - beta) G + alpha U + beta L
    global_response: np.ndarray  # (S, T, d)
    termination: np.ndarray  # (S,) 1 + the last iteration that improved the best global cost
    mappings: np.ndarray  # (S, N) agent carried by each peer
    best_simulation: int = 0
    config: dict = field(default_factory=dict)

    @property
    def response(self) -> np.ndarray:
        """The final global response of the best simulation."""
        return self.global_response[self.best_simulation, -1]


def solve(plans, target=None, *, local_costs=None, iterations: int = 40, children: int = 2,
          alpha: float = 0.0, beta: float = 0.0, cost: str = "rss", scaling: str = "unit-length",
          simulations: int = 1, seed: int = 0, java_compat: bool = False, scores=None,
          local_cost: str = "INDEX", mapping=None, shuffle: int = 0) -> EposResult:
    """Run I-EPOS.

    Args:
        plans: ``(N, P, d)`` possible plans.
        target: ``(d,)`` goal signal for ``RSS``, ``RMSE``, ``XCORR``, ``SQR`` and ``MIS``.
        local_costs: ``(N, P)`` local cost of each plan (overrides ``local_cost``/``scores``).
        iterations: learning iterations (iteration 0 is the greedy pass).
        children: tree fan-out k.
        alpha: weight of the unfairness (``alpha + beta <= 1``).
        beta: weight of the local cost.
        cost: ``var``, ``rss``, ``rmse``, ``xcorr`` or ``sqr``.
        scaling: ``unit-length``, ``std`` or ``min-max`` (for ``rss``).
        simulations: independent runs, each with a reshuffled agent-to-vertex mapping.
        seed: seeds the tie-breaking and reshuffling in the default mode (ignored with
            ``java_compat``, whose seeds are the Java program's).
        java_compat: reproduce the Java program exactly (see the module docstring).
        scores: ``(N, P)`` plan scores, for the ``DISC`` and ``PREF`` local costs.
        local_cost: ``INDEX`` (plan position), ``DISC`` (score) or ``PREF`` (1 - score).
        mapping: ``(N,)`` initial agent-to-vertex mapping, a permutation of ``0..N-1``: vertex
            (peer) ``p`` carries the plans of agent ``mapping[p]`` (default: the identity).
        shuffle: passes of a shuffle applied to ``mapping`` before simulation 0 (Java's key
            ``shuffle``): with ``java_compat``, ``Collections.shuffle`` with one
            ``java.util.Random(0)`` for all passes; in the default mode, permutations drawn from
            ``numpy.random.default_rng(seed)``, the generator that then reshuffles the later
            simulations.

    Returns:
        An :class:`EposResult`.
    """
    plans = np.asarray(plans, dtype=np.float64)
    if plans.ndim != 3 or 0 in plans.shape:
        raise ValueError(f"plans must be a non-empty (N, P, d) array, got shape {plans.shape}")
    if not np.all(np.isfinite(plans)):
        raise ValueError("plans contain a NaN or infinite value")
    n, p, d = plans.shape
    if not (isinstance(iterations, (int, np.integer)) and iterations >= 1):
        raise ValueError(f"iterations must be an integer >= 1, got {iterations!r}")
    if not (isinstance(children, (int, np.integer)) and children >= 1):
        raise ValueError(f"children must be an integer >= 1, got {children!r}")
    if not (isinstance(simulations, (int, np.integer)) and simulations >= 1):
        raise ValueError(f"simulations must be an integer >= 1, got {simulations!r}")
    if not (isinstance(shuffle, (int, np.integer)) and shuffle >= 0):
        raise ValueError(f"shuffle must be an integer >= 0, got {shuffle!r}")
    if mapping is None:
        mapping = np.arange(n)
    else:
        mapping = np.asarray(mapping)
        if mapping.shape != (n,) or not np.array_equal(np.sort(mapping), np.arange(n)):
            raise ValueError(f"mapping must be a permutation of 0..{n - 1} (one agent per vertex)")
        mapping = mapping.astype(np.int64)
    if not (0 <= alpha <= 1 and 0 <= beta <= 1 and alpha + beta <= 1):
        raise ValueError(f"need 0 <= alpha, beta and alpha + beta <= 1, got alpha={alpha}, beta={beta}")
    cost_name, scaling_name = cost.upper(), scaling.upper()
    if cost_name not in GLOBAL_COSTS:
        raise ValueError(f"unknown cost {cost!r}; choose one of {', '.join(GLOBAL_COSTS)}")
    if scaling_name not in SCALINGS:
        raise ValueError(f"unknown scaling {scaling!r}; choose one of {', '.join(SCALINGS)}")
    if target is not None:
        target = np.asarray(target, dtype=np.float64).reshape(-1)
        if len(target) != d:
            raise ValueError(f"the target has {len(target)} values but plans have {d} dimensions")
    global_cost = GlobalCost(cost_name, goal=target, scaling=scaling_name, exact=java_compat,
                             goal_scaling="STD" if java_compat else None)
    if local_costs is None:
        if local_cost.upper() != "INDEX" and scores is None:
            raise ValueError(f"the {local_cost} local cost needs plan scores")
        lc = plan_local_costs(local_cost, np.zeros((n, p)) if scores is None else scores)
    else:
        lc = np.asarray(local_costs, dtype=np.float64)
    if lc.shape != (n, p):
        raise ValueError(f"local costs must have shape {(n, p)}, got {lc.shape}")
    if local_cost.upper() not in LOCAL_COSTS:
        raise ValueError(f"unknown local cost {local_cost!r}; choose one of {', '.join(LOCAL_COSTS)}")

    run = _Run(plans, lc, global_cost, Tree(n, int(children)), alpha=float(alpha), beta=float(beta),
               iterations=int(iterations), java_compat=java_compat)
    if java_compat:
        master = JavaRandom(0)
        shuffle_rng = None
        initial_rng = JavaRandom(0)
        for _ in range(shuffle):
            mapping = np.asarray(java_shuffle(mapping.tolist(), initial_rng))
    else:
        master = None
        shuffle_rng = np.random.default_rng(seed)
        for _ in range(shuffle):
            mapping = shuffle_rng.permutation(mapping)
    records = []
    for s in range(simulations):
        if s > 0:
            if java_compat:
                mapping = np.asarray(java_shuffle(mapping.tolist(), JavaRandom(s)))
            else:
                mapping = shuffle_rng.permutation(mapping)
        if java_compat:
            tie_rngs = [JavaRandom(master.next_long()) for _ in range(n)]
            records.append(run.simulate(mapping, java_rngs=tie_rngs))
        else:
            records.append(run.simulate(mapping, numpy_rng=np.random.default_rng([seed, s])))
    stack = {key: np.stack([r[key] for r in records]) for key in records[0]}
    final = stack["complex_cost"][:, -1]
    best = int(np.argmin(final))
    return EposResult(
        selected=stack["selections"][best, -1].copy(),
        selections=stack["selections"], global_cost=stack["global_cost"],
        local_cost=stack["local_cost"], unfairness=stack["unfairness"],
        complex_cost=stack["complex_cost"], global_response=stack["global_response"],
        termination=_termination(stack["global_cost"]), mappings=stack["mapping"],
        best_simulation=best,
        config=dict(iterations=int(iterations), children=int(children), alpha=alpha, beta=beta,
                    cost=cost_name, scaling=scaling_name, simulations=int(simulations), seed=seed,
                    java_compat=java_compat, shuffle=int(shuffle)),
    )


def _termination(global_cost: np.ndarray) -> np.ndarray:
    """1 + the last iteration that improved on the best global cost so far (per simulation)."""
    out = np.ones(len(global_cost), np.int64)
    for s, costs in enumerate(global_cost):
        best = np.minimum.accumulate(costs)
        improved = np.flatnonzero(costs[1:] < best[:-1])
        out[s] = 1 + (int(improved[-1]) + 1 if len(improved) else 0)
    return out


def _unfairness(total: np.ndarray, total_sq: np.ndarray, n) -> np.ndarray:
    """Population std from sums, as the Java tool computes it (tiny negatives -> 0)."""
    mean = total / n
    diff = total_sq / n - mean * mean
    diff = np.where(np.abs(diff) < 1e-9, 0.0, diff)
    return np.sqrt(np.maximum(diff, 0.0))


class _Run:
    """One problem instance; :meth:`simulate` runs all iterations for one agent mapping."""

    def __init__(self, plans, lc, cost: GlobalCost, tree: Tree, *, alpha, beta, iterations,
                 java_compat) -> None:
        self.plans, self.lc, self.cost, self.tree = plans, lc, cost, tree
        self.alpha, self.beta, self.iterations = alpha, beta, iterations
        self.java = java_compat
        self.multi = alpha > 0 or beta > 0
        self.levels = tree.levels
        self.kids = [tree.child_slots(lv) for lv in self.levels]
        self.sizes = tree.subtree_sizes().astype(np.float64)
        k = tree.children
        # Combination c keeps child j's new response when bit j of c is set (Java's order).
        self.combo_bits = ((np.arange(2**k)[:, None] >> np.arange(k)) & 1).astype(bool)

    # -------------------------------------------------------------- selection

    def _combined(self, g, total, total_sq, n_agents):
        if not self.multi:
            return g
        unf = _unfairness(total, total_sq, n_agents)
        local = total / n_agents
        return (1 - self.alpha - self.beta) * g + self.alpha * unf + self.beta * local

    def _argmin(self, costs: np.ndarray, slots: np.ndarray, rngs) -> np.ndarray:
        """Row-wise arg-min with the tie-breaking of the mode (Java: reservoir sampling in scan
        order with the slot's own ``Random``; default: uniform among the tied minima)."""
        choice = np.argmin(np.where(np.isnan(costs), np.inf, costs), axis=1)
        if self.java:
            running = np.fmin.accumulate(costs, axis=1)
            tie = np.any(costs[:, 1:] == running[:, :-1], axis=1)
            for row in np.flatnonzero(tie):
                choice[row] = _java_scan(costs[row], rngs[slots[row]])
        else:
            best = costs[np.arange(len(costs)), choice][:, None]
            tied = costs == best
            ties = tied.sum(axis=1) > 1
            if ties.any():
                # A uniform pick among each row's tied minima: the tied entry with the largest
                # random key.
                keys = np.where(tied[ties], rngs.random((int(ties.sum()), costs.shape[1])), -1.0)
                choice[ties] = np.argmax(keys, axis=1)
        return choice

    # -------------------------------------------------------------- one simulation

    def simulate(self, mapping: np.ndarray, java_rngs=None, numpy_rng=None) -> dict:
        tree, n = self.tree, self.tree.n
        d = self.plans.shape[2]
        peers = n - 1 - np.arange(n)  # peer at each slot
        agent_of_slot = mapping[peers]
        # Plans stay indexed by agent (no copy per simulation); slots gather them as needed, or
        # take a view when slot s holds agent N - 1 - s (the unshuffled tree).
        self.slot_agent = agent_of_slot
        self.reversed_view = bool(np.array_equal(agent_of_slot, np.arange(n)[::-1]))
        lc = self.lc[agent_of_slot]  # (slot, P)
        self.plan_moments = (tuple(m_[agent_of_slot] for m_ in self.cost.moments(self.plans))
                             if self.cost.by_moments else None)
        # Java: each peer's own Random, looked up by slot; default: one NumPy generator.
        tie_source = [java_rngs[peer] for peer in peers] if self.java else numpy_rng

        # Effective (last approved) state per slot.
        sel = np.zeros(n, np.int64)
        subtree = np.zeros((n, d))  # T: subtree response as the parent sees it
        sub_sum = np.zeros(n)
        sub_sq = np.zeros(n)
        agg = np.zeros((n, d))  # A: approved children's responses
        agg_sum = np.zeros(n)
        agg_sq = np.zeros(n)
        own_prev = np.zeros((n, d))  # previous plan vector
        own_prev_lc = np.zeros(n)
        if self.java:
            # The Java agent's initial "previous plan" is a zeroed copy of plan 0 that keeps
            # plan 0's index and score; its local cost is subtracted once at iteration 0.
            own_prev_lc = lc[:, 0].copy()
        response = np.zeros(d)
        g_sum = g_sq = 0.0

        T = self.iterations
        out = dict(selections=np.zeros((T, n), np.int64), global_cost=np.zeros(T),
                   local_cost=np.zeros(T), unfairness=np.zeros(T), complex_cost=np.zeros(T),
                   global_response=np.zeros((T, d)), mapping=mapping.copy())
        for it in range(T):
            new_sel = sel.copy()
            new_sub, new_sub_sum, new_sub_sq = subtree.copy(), sub_sum.copy(), sub_sq.copy()
            new_agg, new_agg_sum, new_agg_sq = agg.copy(), agg_sum.copy(), agg_sq.copy()
            approvals = np.ones((n, tree.children), bool)
            n_agents = self.sizes if it == 0 else np.full(n, float(n))
            chunk = self._chunk(tree.children, d)
            for depth in range(len(self.levels) - 1, -1, -1):
                slots, kids = self.levels[depth], self.kids[depth]
                for lo in range(0, len(slots), chunk):
                    part = slice(lo, lo + chunk)
                    self._level(it, slots[part], kids[part], lc, n_agents, response, g_sum,
                                g_sq, own_prev, own_prev_lc, agg, agg_sum, agg_sq, subtree,
                                sub_sum, sub_sq, new_sel, new_sub, new_sub_sum, new_sub_sq,
                                new_agg, new_agg_sum, new_agg_sq, approvals, tie_source)
            # Top-down: a rejected node reverts with its whole subtree.
            effective = np.ones(n, bool)
            for depth in range(1, len(self.levels)):
                slots = self.levels[depth]
                parents = tree.parent(slots)
                which = (slots - 1) % tree.children
                effective[slots] = effective[parents] & approvals[parents, which]
            keep = effective
            sel = np.where(keep, new_sel, sel)
            subtree = np.where(keep[:, None], new_sub, subtree)
            sub_sum = np.where(keep, new_sub_sum, sub_sum)
            sub_sq = np.where(keep, new_sub_sq, sub_sq)
            agg = np.where(keep[:, None], new_agg, agg)
            agg_sum = np.where(keep, new_agg_sum, agg_sum)
            agg_sq = np.where(keep, new_agg_sq, agg_sq)
            own_prev = self.plans[agent_of_slot, sel]
            own_prev_lc = lc[np.arange(n), sel]
            response = subtree[0].copy()
            g_sum, g_sq = float(sub_sum[0]), float(sub_sq[0])

            g = float(self.cost(response[None])[0])
            unf = float(_unfairness(np.array(g_sum), np.array(g_sq), n))
            local = g_sum / n
            out["selections"][it, agent_of_slot] = sel
            out["global_cost"][it] = g
            out["local_cost"][it] = local
            out["unfairness"][it] = unf
            out["complex_cost"][it] = (1 - self.alpha - self.beta) * g + self.alpha * unf + self.beta * local
            out["global_response"][it] = response
        return out

    def _chunk(self, k, d) -> int:
        cands = max(self.plans.shape[1], 2**k)
        return max(1, _CHUNK_ELEMENTS // (cands * d))

    def _level(self, it, slots, kids, lc, n_agents, response, g_sum, g_sq, own_prev,
               own_prev_lc, agg, agg_sum, agg_sq, subtree, sub_sum, sub_sq, new_sel, new_sub,
               new_sub_sum, new_sub_sq, new_agg, new_agg_sum, new_agg_sq, approvals, tie_source):
        """Bottom-up work for the slots of one level (their children are already done)."""
        m, k = len(slots), self.tree.children
        d = self.plans.shape[2]
        has = kids >= 0
        safe = np.where(has, kids, 0)
        # Children's previous and new subtree responses; missing children contribute zeros.
        prev_t = np.where(has[..., None], subtree[safe], 0.0)  # (m, k, d)
        new_t = np.where(has[..., None], new_sub[safe], 0.0)
        prev_s = np.where(has, sub_sum[safe], 0.0)
        new_s = np.where(has, new_sub_sum[safe], 0.0)
        prev_q = np.where(has, sub_sq[safe], 0.0)
        new_q = np.where(has, new_sub_sq[safe], 0.0)
        inner = has.any(axis=1)
        approve = np.ones((m, k), bool)
        if it > 0 and inner.any():
            rows = np.flatnonzero(inner)
            bits = self.combo_bits  # (C, k)
            n_kids = has[rows].sum(axis=1)
            others = np.broadcast_to(response, (len(rows), d)).copy()
            others_s = np.full(len(rows), g_sum)
            others_q = np.full(len(rows), g_sq)
            for j in range(k):
                others -= prev_t[rows, j]
                others_s -= prev_s[rows, j]
                others_q -= prev_q[rows, j]
            combo = np.zeros((len(rows), len(bits), d))
            combo_s = np.zeros((len(rows), len(bits)))
            combo_q = np.zeros((len(rows), len(bits)))
            for j in range(k):
                take = bits[:, j]
                combo += np.where(take[None, :, None], new_t[rows, j][:, None, :], prev_t[rows, j][:, None, :])
                combo_s += np.where(take[None, :], new_s[rows, j][:, None], prev_s[rows, j][:, None])
                combo_q += np.where(take[None, :], new_q[rows, j][:, None], prev_q[rows, j][:, None])
            g = self.cost.of_sums(others, combo)
            costs = self._combined(g, others_s[:, None] + combo_s, others_q[:, None] + combo_q,
                                   n_agents[slots[rows]][:, None])
            # Children fill a node left to right, so a node with c < k children has exactly the
            # combinations 0 .. 2^c - 1 (those that take no missing child), in Java's scan order.
            real = np.arange(len(bits))[None, :] < (2 ** n_kids)[:, None]
            costs = np.where(real, costs, np.inf)
            chosen = self._argmin(costs, slots[rows], tie_source)
            approve[rows] = bits[chosen]
        approve &= has
        approvals[slots] = approve
        a = np.zeros((m, d))
        a_s = np.zeros(m)
        a_q = np.zeros(m)
        for j in range(k):
            a += np.where(approve[:, j, None], new_t[:, j], prev_t[:, j])
            a_s += np.where(approve[:, j], new_s[:, j], prev_s[:, j])
            a_q += np.where(approve[:, j], new_q[:, j], prev_q[:, j])
        other = response - own_prev[slots] - agg[slots] + a
        cur_s = g_sum - agg_sum[slots] + a_s - own_prev_lc[slots]
        cur_q = g_sq - agg_sq[slots] + a_q - own_prev_lc[slots] ** 2
        if it == 0 and not self.java:
            cur_s, cur_q = a_s, a_q
        my_lc = lc[slots]
        if self.reversed_view:  # slots of a chunk are contiguous: agents n-1-hi .. n-1-lo
            n = self.tree.n
            my_plans = self.plans[n - 1 - slots[-1]:n - slots[0]][::-1]
        else:
            my_plans = self.plans[self.slot_agent[slots]]
        g = self.cost.of_sums(other, my_plans,
                              None if self.plan_moments is None else tuple(m_[slots] for m_ in self.plan_moments))
        costs = self._combined(g, cur_s[:, None] + my_lc, cur_q[:, None] + my_lc * my_lc,
                               n_agents[slots][:, None])
        choice = self._argmin(costs, slots, tie_source)
        rows = np.arange(m)
        chosen_lc = my_lc[rows, choice]
        new_sel[slots] = choice
        new_agg[slots] = a
        new_agg_sum[slots] = a_s
        new_agg_sq[slots] = a_q
        new_sub[slots] = a + my_plans[rows, choice]
        new_sub_sum[slots] = a_s + chosen_lc
        new_sub_sq[slots] = a_q + chosen_lc * chosen_lc


def _java_scan(costs: np.ndarray, rng: JavaRandom) -> int:
    """``Optimization.extendedOptimization``: first minimum, reservoir-sampled on exact ties."""
    best, chosen, count = np.inf, -1, 0
    for i, c in enumerate(costs.tolist()):
        if c < best:
            best, chosen, count = c, i, 1
        elif c == best:
            count += 1
            if rng.next_double() <= 1.0 / count:
                chosen = i
    return chosen
