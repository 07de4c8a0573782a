"""The table of docs/network.md: every mechanism on one day of each ACN site with its network, and
the feeders preset on a workplace day (``python -m benchmarks.network_table``, about a minute).

Prints a markdown table: delivered energy, welfare, node-slots over their limit and at it, the
station's slots over its limit, and the mechanism's time.
"""

from __future__ import annotations

from evsim import limit_blas_threads

limit_blas_threads()

import sys
import tempfile
from pathlib import Path

CASES = [
    ("acn_caltech, 2019-07-01", ["scenario=acn_caltech", "network=acn_caltech"]),
    ("acn_jpl, 2019-07-01", ["scenario=acn_jpl", "network=acn_jpl"]),
    ("workplace_day, 300 sessions", ["scenario=workplace_day", "scenario.n_sessions=300", "network=feeders"]),
]
MECHANISMS = ["offline_optimal", "lagrangian_mpc", "centralised", "llf", "edf", "round_robin", "uncontrolled"]


def main(argv=None) -> int:
    from hydra import compose, initialize_config_module

    from evsim.app import run
    rows = ["| case | mechanism | delivered kWh | welfare EUR | node-slots over / at limit | station slots over "
            "| mechanism time [s] |", "| --- | --- | --- | --- | --- | --- | --- |"]
    with tempfile.TemporaryDirectory() as tmp, initialize_config_module("evsim.conf", version_base="1.3"):
        for label, overrides in CASES:
            for m in MECHANISMS:
                cfg = compose("config", overrides=[*overrides, f"mechanism={m}", "output.figures=false",
                                                   "output.progress=never"])
                s = run(cfg, Path(tmp) / f"{label}-{m}".replace(" ", "_").replace(",", ""), write=False).summary
                rows.append(f"| {label} | {m} | {s['energy_delivered_kwh']:.1f} | {s['social_welfare_eur']:.2f} | "
                            f"{s['node_slots_over_limit']} / {s['node_slots_at_limit']} | {s['slots_over_limit']} | "
                            f"{s['mechanism_time_s']:.2f} |")
                print(rows[-1], file=sys.stderr, flush=True)
    print("\n".join(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
