"""Slot-length invariance on real ACN days: ``python -m benchmarks.dt_invariance [DATE ...]``.

Runs ``lagrangian_mpc`` on JPL weekdays (150 kW station, announced departures) at 5, 15 and
30-minute slots and prints, per day, the ratios to the 15-minute run of the price maximum, what
drivers pay per kWh and the energy delivered (the table of docs/formulation.md, "Slot length").
"""

from __future__ import annotations

from evsim import limit_blas_threads

limit_blas_threads()

import sys

from hydra import compose, initialize_config_module

from evsim.app import run

DAYS = ("2019-05-06", "2019-06-03", "2019-06-10", "2019-07-10", "2019-07-22", "2019-08-08")


def measure(date: str, mechanism: str = "lagrangian_mpc") -> dict:
    out = {}
    for dt in (5, 15, 30):
        cfg = compose("config", overrides=[f"mechanism={mechanism}", "scenario=acn_jpl", f"scenario.date={date}",
                                           f"scenario.dt_h={dt / 60}", "output.progress=never",
                                           "output.figures=false", "output.ev_slots=false"])
        s = run(cfg, "unused", write=False).summary
        out[dt] = {"price_max": s["price_max_c_per_kwh"], "delivered": s["energy_delivered_kwh"],
                   "paid": 100 * s["drivers_paid_eur"] / s["energy_delivered_kwh"]}
    return out


def main(argv: list[str]) -> int:
    days = argv or DAYS
    print("| JPL day | paid per kWh at 5 / 15 / 30 min [c] | paid 5:15 | paid 30:15 | price max at 15 min [c/kWh] | "
          "price max 5:15, 30:15 | delivered 5:15 |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    with initialize_config_module("conf", version_base="1.3"):
        for day in days:
            m = measure(day)
            b = m[15]
            print(f"| {day} | {m[5]['paid']:.1f} / {b['paid']:.1f} / {m[30]['paid']:.1f} | "
                  f"{m[5]['paid'] / b['paid']:.3f} | {m[30]['paid'] / b['paid']:.3f} | {b['price_max']:.1f} | "
                  f"{m[5]['price_max'] / b['price_max']:.3f}, {m[30]['price_max'] / b['price_max']:.3f} | "
                  f"{m[5]['delivered'] / b['delivered']:.3f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
