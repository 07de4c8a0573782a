"""The ``network`` config group made a `Network`: a tree of nodes given in the config
(``network.nodes``), or a generated site (``network.site``: the ACN sites' presets,
`evsim.network.acn`; a city, `evsim.network.city`)."""

from __future__ import annotations

import inspect
from collections.abc import Callable
from functools import partial

from evsim.errors import ConfigError
from evsim.network import Network, acn, linear_network
from evsim.network.city import city

__all__ = ["build_network", "tree_network"]


def tree_network(cfg, station_limit_kw: float) -> Network:
    """A tree from ``network.nodes``: each node names its ``parent`` (the root when omitted), its
    ``limit_kw`` (a number, or a daily profile of equal steps) or ``limit_share`` of the station
    limit, and, on a leaf, its ``evses`` (a count, or a list of station ids). A node carries the
    EVSEs of every leaf below it."""
    nodes = list(cfg.nodes)
    root = str(cfg.root)
    names = [str(nd["name"]) for nd in nodes]
    parent = {str(nd["name"]): str(nd.get("parent") or root) for nd in nodes}
    for i, nd in enumerate(nodes):
        where = f"network.nodes[{i}]"
        if parent[names[i]] not in parent and parent[names[i]] != root:
            raise ConfigError(f"{where}.parent={parent[names[i]]!r} is invalid: allowed: {root!r} or a node of "
                              f"the network ({', '.join(names)})")
        given = [k for k in ("limit_kw", "limit_share") if nd.get(k) is not None]
        if len(given) != 1:
            raise ConfigError(f"{where} ({names[i]}) is invalid: give exactly one of limit_kw, limit_share")
        if nd.get("limit_share") is not None and not float(nd["limit_share"]) > 0:
            raise ConfigError(f"{where}.limit_share={nd['limit_share']!r} is invalid: must be > 0 "
                              "(a share of the station limit)")
    for name in names:  # no cycles: every chain of parents reaches the root
        seen, at = set(), name
        while at != root:
            if at in seen:
                raise ConfigError(f"network.nodes: node {name!r} is in a cycle of parents; each chain must reach "
                                  f"the root {root!r}")
            seen.add(at)
            at = parent[at]
    leaves, evse_ids, named = {}, [], None
    for i, nd in enumerate(nodes):
        ev = nd.get("evses")
        if ev is None:
            continue
        if isinstance(ev, int) and not isinstance(ev, bool):
            if ev < 1:
                raise ConfigError(f"network.nodes[{i}].evses={ev!r} is invalid: a count >= 1 or a list of station ids")
            ids, is_named = [f"{names[i]}-{j + 1:02d}" for j in range(ev)], False
        else:
            ids, is_named = [str(x) for x in ev], True
        if named is not None and named != is_named:
            raise ConfigError(f"network.nodes[{i}].evses is invalid: give every leaf a count or every leaf a list "
                              "of station ids, not both")
        named = is_named
        leaves[names[i]] = ids
        evse_ids += ids
    if not evse_ids and nodes:
        raise ConfigError("network.nodes is invalid: no node has evses (the leaves must say which EVSEs they carry)")
    constraints = []
    for i, nd in enumerate(nodes):
        below = [leaf for leaf in leaves if _under(leaf, names[i], parent, root)]
        terms = {e: 1.0 for leaf in below for e in leaves[leaf]}
        limit = (float(nd["limit_share"]) * station_limit_kw if nd.get("limit_share") is not None
                 else (list(nd["limit_kw"]) if not isinstance(nd["limit_kw"], (int, float)) else float(nd["limit_kw"])))
        constraints.append((names[i], parent[names[i]], limit, terms))
    return linear_network(str(cfg.name), root, constraints, evse_ids, named=bool(named),
                          source=str(cfg.get("source") or "evsim's configuration"))


def _under(node: str, ancestor: str, parent: dict, root: str) -> bool:
    at = node
    while at != root:
        if at == ancestor:
            return True
        at = parent[at]
    return False


def build_network(cfg, station_limit_kw: float) -> Network | None:
    """The run's `Network` from the ``network`` config group; None for a station limit alone."""
    if cfg is None:
        return None
    site = cfg.get("site")
    if site:
        builders: dict[str, Callable[..., Network]] = {"acn_caltech": acn.caltech, "acn_jpl": acn.jpl,
                                                       "city": partial(city, station_limit_kw)}
        if site not in builders:
            raise ConfigError(f"network.site={site!r} is invalid: allowed: {', '.join(builders)}, or null with "
                              "network.nodes")
        if cfg.get("nodes"):
            raise ConfigError(f"network.nodes is invalid with network.site={site!r}: give one of them")
        options = dict(cfg.get("site_options") or {})
        allowed = list(inspect.signature(builders[site]).parameters)  # (the city's supply is bound already)
        unknown = sorted(set(options) - set(allowed))
        if unknown:
            raise ConfigError(f"network.site_options.{unknown[0]} is invalid for network.site={site!r}: allowed keys: "
                              f"{', '.join(allowed)}")
        return builders[site](**options)
    if not cfg.get("nodes"):
        return None
    return tree_network(cfg, station_limit_kw)
