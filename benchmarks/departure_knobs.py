"""What each knob of the information model is worth on the JPL weeks of docs/real_weeks.md
(``python -m benchmarks.departure_knobs``, about a minute): ``lagrangian_mpc``'s delivered energy
and its share of ``offline_optimal``'s, one row per setting, one column per week. docs/departures.md
quotes the table.
"""

from __future__ import annotations

from evsim import limit_blas_threads

limit_blas_threads()

import tempfile
from pathlib import Path

WEEKS = ["2019-06-03", "2019-07-22", "2019-08-05"]
SETTINGS = [
    ("overstays re-estimated, announcements trusted (`departure_risk=none`), no time preference",
     ["market.departure_risk=none", "scenario.ev.time_preference_c_per_kwh_h=0"]),
    ("+ time preference 3 c/kWh/h", ["market.departure_risk=none"]),
    ("+ early value, one pooled history (`market.departure_stay_bins_h=[]`)", ["market.departure_stay_bins_h=[]"]),
    ("+ the history by announced stay (the default)", []),
    ("default, time preference 12 c/kWh/h", ["scenario.ev.time_preference_c_per_kwh_h=12"]),
    ("real departures given (`departure_info=actual`), no risk, no time preference",
     ["scenario.departure_info=actual", "market.departure_risk=none", "scenario.ev.time_preference_c_per_kwh_h=0"]),
    ("real departures given, default otherwise", ["scenario.departure_info=actual"]),
    ("`llf` (announced departures)", ["mechanism=llf"]),
]


def main() -> int:
    from hydra import compose, initialize_config_module

    from evsim.app import run

    def delivered(tmp, overrides):
        cfg = compose("config", overrides=["scenario=acn_jpl", "scenario.n_days=7", "output.figures=false",
                                           "output.progress=never", *overrides])
        return run(cfg, Path(tmp) / "r", write=False).summary["energy_delivered_kwh"]

    with tempfile.TemporaryDirectory() as tmp, initialize_config_module("evsim.conf", version_base="1.3"):
        bound = {w: delivered(tmp, [f"scenario.date={w}", "mechanism=offline_optimal"]) for w in WEEKS}
        rows = ["| settings (JPL) | " + " | ".join(f"{w} [kWh] (%)" for w in WEEKS) + " |",
                "| --- |" + " --- |" * len(WEEKS),
                "| `offline_optimal` (knows the real departures) | "
                + " | ".join(f"{bound[w]:,.1f} (100)" for w in WEEKS) + " |"]
        for label, overrides in SETTINGS:
            got = {w: delivered(tmp, [f"scenario.date={w}", *overrides]) for w in WEEKS}
            rows.append(f"| {label} | " + " | ".join(f"{got[w]:,.1f} ({100 * got[w] / bound[w]:.1f})" for w in WEEKS)
                        + " |")
    print("\n".join(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
