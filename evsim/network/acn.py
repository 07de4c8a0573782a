"""The ACN sites' networks, as acnportal publishes them (``acnportal.acnsim.network.sites``:
``CaltechACN`` and ``jpl_acn``; the facts: which EVSE sits on which panel and phase pair, and the
panels' and transformers' ratings).

Both sites feed their EVSEs line to line at 208 V from three-phase panels: an EVSE on phase pair
AB draws ``I_ab``, and the line currents are ``I_a = I_ab - I_ca``, ``I_b = I_bc - I_ab``,
``I_c = I_ca - I_bc`` (phasors). A delta-wye transformer with turns ratio ``n`` draws
``(I_a - I_c) / n`` on its primary's line a (and so on). Each constraint bounds the magnitude
of such a combination, ``|sum_j a_j I_j|``; evsim keeps it linear with ``sum_j |a_j| I_j``, an
upper bound of the magnitude (`evsim.network`), and turns currents into power at the EVSEs'
voltage: ``P_j = V I_j / 1000``, so a limit of ``L`` amps is ``L V / 1000`` kW of EVSE power.
"""

from __future__ import annotations

import math

from evsim.network import Network, linear_network

__all__ = ["ACNPORTAL", "caltech", "jpl"]

ACNPORTAL = "acnportal (github.com/zach401/acnportal), acnsim/network/sites"


class _Current(dict):
    """A linear combination of EVSE currents: station id -> real coefficient."""

    def __add__(self, other):
        out = _Current(self)
        for k, v in other.items():
            out[k] = out.get(k, 0.0) + v
        return out

    def __sub__(self, other):
        return self + other * -1.0

    def __mul__(self, c: float):
        return _Current({k: v * c for k, v in self.items()})

    __rmul__ = __mul__


def _of(ids) -> _Current:
    return _Current({i: 1.0 for i in ids})


def _lines(ab, bc, ca) -> dict[str, _Current]:
    """The line currents of a panel with EVSEs ``ab``, ``bc``, ``ca`` on its phase pairs."""
    AB, BC, CA = _of(ab), _of(bc), _of(ca)
    return {"a": AB - CA, "b": BC - AB, "c": CA - BC}


def _kw(amps: float, voltage_v: float) -> float:
    return amps * voltage_v / 1000.0


def caltech(transformer_kw: float = 150.0, voltage_v: float = 208.0, pod_a: float = 80.0) -> Network:
    """The Caltech ACN garage: 54 EVSEs on one 150 kVA delta-wye transformer (277 V line to
    neutral on its primary, 120 V on its secondary, turns ratio 4); 8 ClipperCreek and 8
    AeroVironment EVSEs in two pods of 80 A each, all on phase pair AB."""
    cc_pod = ["CA-322", "CA-493", "CA-496", "CA-320", "CA-495", "CA-321", "CA-323", "CA-494"]
    av_pod = ["CA-324", "CA-325", "CA-326", "CA-327", "CA-489", "CA-490", "CA-491", "CA-492"]
    ab = [f"CA-{i}" for i in (308, 508, 303, 513, 310, 506, 316, 500, 318, 498)] + cc_pod + av_pod
    bc = [f"CA-{i}" for i in (304, 512, 305, 511, 313, 503, 311, 505, 317, 499)] + ["CA-148", "CA-149", "CA-212",
                                                                                      "CA-213"]
    ca = [f"CA-{i}" for i in (307, 509, 309, 507, 306, 510, 315, 501, 319, 497, 312, 504, 314, 502)]
    sec = _lines(ab, bc, ca)
    prim = {"a": (sec["a"] - sec["c"]) * 0.25, "b": (sec["b"] - sec["a"]) * 0.25, "c": (sec["c"] - sec["b"]) * 0.25}
    primary_a = transformer_kw * 1000 / 3 / 277  # [A]
    secondary_a = transformer_kw * 1000 / 3 / 120
    constraints = [(f"transformer_primary_{p}", "site", _kw(primary_a, voltage_v), prim[p]) for p in "abc"]
    constraints += [(f"transformer_secondary_{p}", f"transformer_primary_{p}", _kw(secondary_a, voltage_v), sec[p])
                    for p in "abc"]
    constraints += [("cc_pod", "transformer_secondary_a", _kw(pod_a, voltage_v), _of(cc_pod)),
                    ("av_pod", "transformer_secondary_a", _kw(pod_a, voltage_v), _of(av_pod))]
    return linear_network("acn_caltech", "site", constraints, ab + bc + ca, named=True,
                          source=f"{ACNPORTAL}/caltech_acn.py (CaltechACN, transformer_cap={transformer_kw:g} kW)")


def jpl(first_transformer_kw: float = 45.0, third_fourth_transformer_kw: float = 150.0,
        voltage_v: float = 208.0) -> Network:
    """The JPL ACN garage: 52 EVSEs. The first floor's 14 on a 45 kVA transformer (two sub-panels
    of 100 A per phase and its main panel), the third and fourth floors' 19 each on panels of
    225 A per phase under one 150 kVA transformer; both delta-wye, 120 V secondary, ratio 4."""
    sp1 = _lines(["AG-1F12", "AG-1F14"], [], ["AG-1F11", "AG-1F13"])
    sp2 = _lines(["AG-1F03", "AG-1F06"], ["AG-1F01", "AG-1F04"], ["AG-1F02", "AG-1F05"])
    main = _lines(["AG-1F10"], ["AG-1F07", "AG-1F09"], ["AG-1F08"])
    first = {p: main[p] + sp1[p] + sp2[p] for p in "abc"}
    third = _lines(["AG-3F16", "AG-3F17", "AG-3F20", "AG-3F23", "AG-3F25", "AG-3F26", "AG-3F29", "AG-3F33"],
                   ["AG-3F18", "AG-3F21", "AG-3F27", "AG-3F30", "AG-3F31"],
                   ["AG-3F15", "AG-3F19", "AG-3F22", "AG-3F24", "AG-3F28", "AG-3F32"])
    fourth = _lines(["AG-4F35", "AG-4F36", "AG-4F39", "AG-4F42", "AG-4F44", "AG-4F45", "AG-4F48", "AG-4F52"],
                    ["AG-4F37", "AG-4F40", "AG-4F46", "AG-4F49", "AG-4F50"],
                    ["AG-4F34", "AG-4F38", "AG-4F41", "AG-4F43", "AG-4F47", "AG-4F51"])
    upper = {p: third[p] + fourth[p] for p in "abc"}

    def transformer(tag: str, sec: dict, cap_kw: float) -> list:
        # as published: secondary cap / 3 / 120 V per line, primary that times sqrt(3), ratio 4
        sec_a = cap_kw * 1000 / 3 / 120
        prim = {"a": (sec["a"] - sec["c"]) * 0.25, "b": (sec["b"] - sec["a"]) * 0.25, "c": (sec["c"] - sec["b"]) * 0.25}
        out = [(f"{tag}_primary_{p}", "site", _kw(sec_a * math.sqrt(3), voltage_v), prim[p]) for p in "abc"]
        return out + [(f"{tag}_secondary_{p}", f"{tag}_primary_{p}", _kw(sec_a, voltage_v), sec[p]) for p in "abc"]

    constraints = transformer("first_floor_transformer", first, first_transformer_kw)
    constraints += transformer("upper_floors_transformer", upper, third_fourth_transformer_kw)
    for tag, panel, amps, parent in (("first_floor_sp1", sp1, 100.0, "first_floor_transformer_secondary"),
                                     ("first_floor_sp2", sp2, 100.0, "first_floor_transformer_secondary"),
                                     ("third_floor_panel", third, 225.0, "upper_floors_transformer_secondary"),
                                     ("fourth_floor_panel", fourth, 225.0, "upper_floors_transformer_secondary")):
        constraints += [(f"{tag}_{p}", f"{parent}_{p}", _kw(amps, voltage_v), panel[p]) for p in "abc"]
    evses = sorted({e for c in constraints for e in c[3]})
    return linear_network("acn_jpl", "site", constraints, evses, named=True,
                          source=f"{ACNPORTAL}/jpl_acn.py (jpl_acn, transformers {first_transformer_kw:g} and "
                                 f"{third_fourth_transformer_kw:g} kW)")
