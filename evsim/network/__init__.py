"""A site's network of limits: the nodes below the station limit, and the EVSEs hung on them.

The station limit (``scenario.dso.p_l_max_kw``) is the network's *root*: the DSO's connection,
priced by the energy price. Below it a network has ``K`` nodes (a transformer, feeders, panels,
phases), each with a power limit over time, and ``E`` EVSEs. Node ``k`` carries
``load_k = sum_i c_k,g(i) p_i`` of the EVs' powers, with ``g(i)`` the *group* of EV i's EVSE: EVSEs
whose coefficients on every node are equal form one group (a feeder's EVSEs; a panel's EVSEs on
one phase pair), so that the per-node sums are sums over a few groups, never over EVs.

In a tree every coefficient is 1 (a node carries the EVSEs below it). The ACN presets
(`evsim.network.acn`) are three-phase: their constraints bound line currents, phasor sums of the
EVSEs' currents; evsim bounds them linearly, ``|sum_j a_j I_j e^(i phi_j)| <= sum_j |a_j| I_j``,
which never lets the real current exceed its limit and is tighter than it where the phases
balance (docs/network.md says by how much).

`Network` is the site, fixed for a run; `NodeLimits` is what one slot problem (or the whole
run's welfare problem) carries: the groups' coefficients, each EV's group and the limits over
the horizon. `fit_to_limits` is the one rule by which a mechanism's setpoints are cut to the
node limits: the world applies it to every decision that respects limits.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from evsim.counts import RunCounts
from evsim.errors import ConfigError, DataError, ProblemError
from evsim.formulation import over_limit

__all__ = ["Network", "NodeLimits", "fit_to_limits", "linear_network"]

_DAY_MIN = 1440


def _frozen(a, dtype=np.float64) -> np.ndarray:
    arr = np.array(a, dtype=dtype, copy=True)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class Network:
    """A site's nodes and EVSEs (see the module docstring).

    Parameters
    ----------
    name : the preset's name
    root : the name of the station-limit node (the DSO's connection) in ``nodes.parquet``
    node_names, node_parents : the ``K`` nodes below the root and the node each hangs under
        (``root`` for the top ones; for reading only: the loads come from ``coeff``)
    limit_profile_kw : ``(K, P)`` each node's limit over a day in ``P`` equal steps from local
        midnight (``P = 1``: constant) [kW]
    coeff : ``(K, G)`` kW of node load per kW drawn at an EVSE of group g [-]
    evse_ids : the ``E`` EVSEs' names (an ACN ``station_id``, or ``<leaf>-<n>``)
    evse_group : ``(E,)`` each EVSE's group
    named : the EVSEs are real stations (sessions with a ``station_id`` are placed on theirs)
    source : where the topology and its ratings come from
    """

    name: str
    root: str
    node_names: tuple[str, ...]
    node_parents: tuple[str, ...]
    limit_profile_kw: np.ndarray
    coeff: np.ndarray
    evse_ids: tuple[str, ...]
    evse_group: np.ndarray
    named: bool = False
    source: str = ""

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "limit_profile_kw", _frozen(np.atleast_2d(self.limit_profile_kw)))
        set_(self, "coeff", _frozen(np.asarray(self.coeff, dtype=np.float64).reshape(len(self.node_names), -1)))
        set_(self, "evse_group", _frozen(self.evse_group, np.int64))
        K = len(self.node_names)
        if self.limit_profile_kw.shape[0] != K:
            raise ConfigError(f"network {self.name!r}: {self.limit_profile_kw.shape[0]} limit rows for {K} nodes")
        if _DAY_MIN % self.limit_profile_kw.shape[1]:
            raise ConfigError(f"network {self.name!r}: a daily limit profile of {self.limit_profile_kw.shape[1]} "
                              "steps does not divide the day into whole minutes (1440 / steps an integer)")
        bad = np.flatnonzero(~(self.limit_profile_kw >= 0).all(axis=1))
        if bad.size:
            raise ConfigError(f"network.nodes[{self.node_names[bad[0]]}].limit_kw is invalid: must be >= 0 [kW]")
        if len(set(self.node_names) | {self.root}) != K + 1:
            raise ConfigError(f"network {self.name!r}: node names must be unique and differ from the root "
                              f"{self.root!r}: {list(self.node_names)}")
        if len(set(self.evse_ids)) != len(self.evse_ids):
            raise ConfigError(f"network {self.name!r}: EVSE names must be unique")

    @property
    def n_nodes(self) -> int:
        return len(self.node_names)

    @property
    def n_groups(self) -> int:
        return int(self.coeff.shape[1])

    def limits_kw(self, n_slots: int, dt_min: int, start_hour: float) -> np.ndarray:
        """``(K, n_slots)`` each node's limit in each slot of a run that starts ``start_hour``
        after local midnight: the lowest value of its daily profile during the slot."""
        P = self.limit_profile_kw.shape[1]
        if P == 1:
            return np.repeat(self.limit_profile_kw, n_slots, axis=1)
        step = _DAY_MIN // P
        t0 = round(start_hour * 60)
        minute = (t0 + np.arange(n_slots * dt_min)) % _DAY_MIN
        per_minute = self.limit_profile_kw[:, minute // step]
        return per_minute.reshape(self.n_nodes, n_slots, dt_min).min(axis=2)

    def place(self, sessions: pd.DataFrame, rng: np.random.Generator, treatments: dict) -> np.ndarray:
        """Each session's EVSE (an index into ``evse_ids``): its own ``station_id`` where the
        network's EVSEs are real stations and the session names one; else one drawn uniformly
        from the network's EVSEs (counted in ``treatments``)."""
        n = len(sessions)
        if self.named and "station_id" in sessions.columns:
            index = {s: j for j, s in enumerate(self.evse_ids)}
            ids = sessions["station_id"].astype(str).to_numpy()
            evse = np.array([index.get(s, -1) for s in ids], dtype=np.int64)
            missing = np.flatnonzero(evse < 0)
            if missing.size:
                r = int(missing[0])
                raise DataError(f"session {sessions['session_id'].iloc[r]!r} is at station_id {ids[r]!r}, which is "
                                f"not an EVSE of network {self.name!r} ({missing.size} session(s) are not); "
                                f"choose the network of the scenario's site")
            return evse
        if n and self.named:
            treatments["sessions_placed_on_a_drawn_evse"] = n
        return rng.integers(0, len(self.evse_ids), size=n).astype(np.int64)


@dataclass(frozen=True, slots=True, eq=False)
class NodeLimits:
    """The node limits one welfare problem carries.

    Parameters
    ----------
    names : the ``K`` nodes
    coeff : ``(K, G)`` coefficients of the groups (`Network.coeff`)
    group : ``(n,)`` each EV's group
    limit_kw : ``(K, H)`` each node's limit over the horizon [kW]
    prev_price_c_per_kwh : ``(K, H')`` the previous slot's congestion prices, or None
    """

    names: tuple[str, ...]
    coeff: np.ndarray
    group: np.ndarray
    limit_kw: np.ndarray
    prev_price_c_per_kwh: np.ndarray | None = None
    _onehot: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "coeff", _frozen(self.coeff))
        set_(self, "group", _frozen(self.group, np.int64).reshape(-1))
        set_(self, "limit_kw", _frozen(np.atleast_2d(self.limit_kw)))
        if self.prev_price_c_per_kwh is not None:
            set_(self, "prev_price_c_per_kwh", _frozen(np.atleast_2d(self.prev_price_c_per_kwh)))
        K, G = self.coeff.shape
        errors = []
        if len(self.names) != K:
            errors.append(f"{len(self.names)} names for {K} coefficient rows")
        if self.limit_kw.shape[0] != K:
            errors.append(f"limit_kw has {self.limit_kw.shape[0]} rows, expected {K}")
        if self.group.size and (self.group.min() < 0 or self.group.max() >= G):
            errors.append(f"group must be in [0, {G})")
        if not (np.all(np.isfinite(self.coeff)) and np.all(self.coeff >= 0)):
            errors.append("coeff must be finite and >= 0")
        if not np.all(self.limit_kw >= 0):
            errors.append("limit_kw must be >= 0")
        if errors:
            raise ProblemError("invalid NodeLimits: " + "; ".join(errors))
        set_(self, "_onehot", (np.arange(G)[:, None] == self.group[None, :]).astype(np.float64))

    @property
    def n_nodes(self) -> int:
        return int(self.coeff.shape[0])

    @property
    def horizon(self) -> int:
        return int(self.limit_kw.shape[1])

    @property
    def row_coeff(self) -> np.ndarray:
        """``(K, n)`` each EV's coefficient on each node."""
        return self.coeff[:, self.group]

    def group_sums(self, x: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """``(G, ...)`` the sums of ``x`` (one row per EV, or per EV of ``rows``) over each group."""
        return (self._onehot if rows is None else self._onehot[:, rows]) @ x

    def loads(self, p_kw: np.ndarray) -> np.ndarray:
        """``(K, H)`` the nodes' loads of the EVs' powers ``p_kw`` ``(n, H)`` (or ``(n,)``)."""
        return self.coeff @ self.group_sums(p_kw)

    def ev_price(self, mu: np.ndarray) -> np.ndarray:
        """``(n, H)`` what each EV pays on top of the energy price: the congestion prices ``mu``
        ``(K, H)`` of the nodes that carry it, each times its coefficient."""
        return (self.coeff.T @ mu)[self.group]

    def implied(self, margin_kw: float = 0.0) -> np.ndarray:
        """``(K, H)`` True where a node's limit follows from those of the nodes inside it: the
        largest nodes whose groups are all among its own (``inside``) carry at least its
        coefficient on each group, and their limits add up to at most its own less ``margin_kw``
        each. The EVs draw no less than 0, so its load is at most theirs: it cannot bind (a
        transformer over two feeders rated above their sum)."""
        K = self.n_nodes
        on = (self.coeff > 0).astype(np.float64)  # (0 / 1 products: exact in floats, and BLAS's)
        within = (on @ (1.0 - on).T) == 0  # [j, k]: j's groups all among k's
        within[np.arange(K), np.arange(K)] = False
        within &= (on.sum(axis=1) > 0)[:, None]  # (a node over no group is inside none)
        strictly = (within & ~within.T).astype(np.float64)  # j strictly inside k (an equal pair is inside each other)
        largest = (within & ((strictly @ within) == 0)).astype(np.float64)  # inside no other of them
        covered = largest.any(axis=0) & np.all(largest.T @ self.coeff >= self.coeff, axis=1)
        room = largest.T @ self.limit_kw + margin_kw * largest.sum(axis=0)[:, None]
        return covered[:, None] & (self.limit_kw >= room)

    def subset(self, rows: np.ndarray) -> NodeLimits:
        return NodeLimits(names=self.names, coeff=self.coeff, group=self.group[rows], limit_kw=self.limit_kw,
                          prev_price_c_per_kwh=self.prev_price_c_per_kwh)


def fit_to_limits(p_kw: np.ndarray, nodes: NodeLimits | None, counts: RunCounts | None = None) -> np.ndarray:
    """Setpoints ``p_kw`` ``(n,)`` cut to the node limits of the slot (column 0 of
    ``nodes.limit_kw``): the EVs under an overloaded node are scaled down by the same factor, node
    after node. Scaling only lowers loads, so one pass leaves every node within its limit.
    ``counts`` (optional) gains ``slots_node_limit_enforced_by_world`` when a node was over by
    more than rounding."""
    if nodes is None or not nodes.n_nodes or not p_kw.size:
        return p_kw
    p = np.asarray(p_kw, dtype=np.float64).copy()
    rc = nodes.row_coeff
    limit = nodes.limit_kw[:, 0]
    over = False
    for k in range(nodes.n_nodes):  # K nodes (a handful), each a vector operation over the EVs
        load = float(rc[k] @ p)
        if load > limit[k]:
            over |= bool(over_limit(load, limit[k]))
            under = rc[k] > 0
            p[under] *= limit[k] / load
    if over and counts is not None:
        counts.slots_node_limit_enforced_by_world += 1
    return p


# ------------------------------------------------------------------------------ construction
def _groups(columns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique coefficient columns ``(K, G)`` of ``columns`` ``(K, E)`` and each EVSE's group."""
    if columns.shape[1] == 0:
        return np.zeros((columns.shape[0], 0)), np.zeros(0, dtype=np.int64)
    uniq, inverse = np.unique(columns.T, axis=0, return_inverse=True)
    return uniq.T, inverse.reshape(-1).astype(np.int64)


def linear_network(name: str, root: str, constraints: Sequence[tuple[str, str, float | list[float], dict[str, float]]],
                   evse_ids: list[str], *, named: bool, source: str) -> Network:
    """A network of linear constraints: each ``(name, parent, limit_kw or profile, {evse: coeff})``."""
    col = {e: j for j, e in enumerate(evse_ids)}
    K = len(constraints)
    A = np.zeros((K, len(evse_ids)))
    for k, (_, _, _, terms) in enumerate(constraints):
        for e, c in terms.items():
            A[k, col[e]] = abs(c)
    coeff, group = _groups(A)
    limits = [np.atleast_1d(np.asarray(c[2], dtype=np.float64)) for c in constraints]
    P = max((x.size for x in limits), default=1)
    for k, x in enumerate(limits):
        if x.size not in (1, P):
            raise ConfigError(f"network.nodes[{constraints[k][0]}].limit_kw is invalid: a daily profile of "
                              f"{x.size} steps where another node has {P}; give every profile the same steps")
    profile = np.stack([np.broadcast_to(x, P) for x in limits]) if K else np.zeros((0, 1))
    return Network(name=name, root=root, node_names=tuple(c[0] for c in constraints),
                   node_parents=tuple(c[1] for c in constraints), limit_profile_kw=profile, coeff=coeff,
                   evse_ids=tuple(evse_ids), evse_group=group, named=named, source=source)
