"""The table of docs/network.md: every mechanism on one day of each ACN site with its network, and
the feeders preset on a workplace day (``python -m benchmarks.network_table``, about 40 s on 2 cores).

Prints a markdown table: delivered energy, welfare, node-slots over their limit and at it, the
station's slots over its limit, and the mechanism's time. ``--docs`` writes it into
docs/network.md (between its ``<!-- network table -->`` markers) and the JPL day's node figure
under lagrangian_mpc to docs/figures/network_acn_jpl.png.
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


ROOT = Path(__file__).resolve().parent.parent
MARK = "<!-- network table -->"


def main(argv=None) -> int:
    import argparse

    from hydra import compose, initialize_config_module

    from evsim.app import run
    from evsim.plots import plot_nodes, save_figure
    ap = argparse.ArgumentParser(prog="python -m benchmarks.network_table", description=__doc__.split("\n")[0])
    ap.add_argument("--docs", action="store_true", help="write the table and figure into docs/")
    args = ap.parse_args(argv)
    rows = ["| case | mechanism | delivered kWh | welfare EUR | node-slots over / at limit | station slots over "
            "| mechanism time [s] |", "| --- | --- | --- | --- | --- | --- | --- |"]
    with tempfile.TemporaryDirectory() as tmp, initialize_config_module("evsim.conf", version_base="1.3"):
        for label, overrides in CASES:
            for m in MECHANISMS:
                cfg = compose("config", overrides=[*overrides, f"mechanism={m}", "output.figures=false",
                                                   "output.progress=never"])
                res = run(cfg, Path(tmp) / f"{label}-{m}".replace(" ", "_").replace(",", ""), write=False)
                s = res.summary
                if args.docs and label.startswith("acn_jpl") and m == "lagrangian_mpc":
                    fig = plot_nodes(res.nodes, res.slots)
                    fig.suptitle("acn_jpl, 2019-07-01, lagrangian_mpc: node loads against limits (price in orange)")
                    save_figure(fig, ROOT / "docs" / "figures" / "network_acn_jpl.png")
                rows.append(f"| {label} | {m} | {s['energy_delivered_kwh']:.1f} | {s['social_welfare_eur']:.2f} | "
                            f"{s['node_slots_over_limit']} / {s['node_slots_at_limit']} | {s['slots_over_limit']} | "
                            f"{s['mechanism_time_s']:.2f} |")
                print(rows[-1], file=sys.stderr, flush=True)
    table = "\n".join(rows)
    print(table)
    if args.docs:
        page = ROOT / "docs" / "network.md"
        head, _, rest = page.read_text().partition(MARK)
        _, _, tail = rest.partition(MARK)
        page.write_text(f"{head}{MARK}\n{table}\n{MARK}{tail}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
