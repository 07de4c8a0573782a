"""What each knob of the information model is worth on the JPL weeks of docs/real_weeks.md
(``python -m benchmarks.departure_knobs``, about 20 s on 2 cores): ``lagrangian_mpc``'s
delivered energy and its share of ``offline_optimal``'s, one row per setting, one column per
week; with ``--calibrate`` (about half a minute), the grid on other weeks that chose the ACN
scenarios' ``w`` and time preference; with ``--all-weeks`` (about a minute),
every whole week of the bundled months of both sites.
docs/departure_results.md shows the three tables.
"""

from __future__ import annotations

from evsim import limit_blas_threads

limit_blas_threads()

import tempfile
from datetime import date, timedelta
from pathlib import Path

WEEKS = ["2019-06-03", "2019-07-22", "2019-08-05"]
NO_DRIVERS = "scenario.departure_key=none"
SETTINGS = [
    ("announcements trusted (`departure_risk=none`), no time preference, the paper's w = 10",
     ["information.departure_risk=none", "scenario.ev.time_preference_c_per_kwh_h=0", "scenario.ev.w=10", NO_DRIVERS]),
    ("+ time preference 9 c/kWh/h from now", ["information.departure_risk=none", "scenario.ev.w=10", NO_DRIVERS]),
    ("+ early value, one pooled history (`information.departure_stay_bins_h=[]`)",
     ["information.departure_stay_bins_h=[]", "scenario.ev.w=10", NO_DRIVERS]),
    ("+ the history by announced stay", ["scenario.ev.w=10", NO_DRIVERS]),
    ("+ w = 1", [NO_DRIVERS]),
    ("+ each driver's own history (`scenario.departure_key=auto`: the default)", []),
    ("default, time preference 3 c/kWh/h", ["scenario.ev.time_preference_c_per_kwh_h=3"]),
    ("default, time preference 6 c/kWh/h", ["scenario.ev.time_preference_c_per_kwh_h=6"]),
    ("default, time preference 12 c/kWh/h", ["scenario.ev.time_preference_c_per_kwh_h=12"]),
    ("real departures given (`departure_info=actual`), no risk, no time preference",
     ["scenario.departure_info=actual", "information.departure_risk=none",
      "scenario.ev.time_preference_c_per_kwh_h=0"]),
    ("real departures given, default otherwise", ["scenario.departure_info=actual"]),
    ("`llf` (announced departures)", ["mechanism=llf"]),
]


# short of llf by less than this [kWh a week] counts as delivering as much (the tables' resolution)
LLF_TOLERANCE_KWH = 0.01
CALIBRATION_WEEKS = ["2019-05-13", "2019-06-17", "2019-07-08"]  # none of docs/real_weeks.md's
CALIBRATION_W = [1.0, 3.0, 10.0]
CALIBRATION_TP = [3.0, 6.0, 9.0, 12.0]


def week_config(site: str, week: str, overrides=()):
    """The config of one week (7 days from ``week``) of one ACN site, without figures."""
    from hydra import compose, initialize_config_module
    with initialize_config_module("evsim.conf", version_base="1.3"):
        return compose("config", overrides=[f"scenario={site}", "scenario.n_days=7", f"scenario.date={week}",
                                            "output.figures=false", "output.progress=never", *overrides])


def _delivered(job: tuple[str, str, tuple[str, ...]]) -> float:
    """One week of one site under the overrides: ``lagrangian_mpc``'s (or the overridden
    mechanism's) delivered energy [kWh]."""
    from evsim.app import run

    site, week, overrides = job
    with tempfile.TemporaryDirectory() as tmp:
        res = run(week_config(site, week, overrides), Path(tmp) / "r", write=False)
        return float(res.summary["energy_delivered_kwh"])


def _run_all(jobs: list) -> list[float]:
    from concurrent.futures import ProcessPoolExecutor
    with ProcessPoolExecutor(max_workers=2) as pool:  # the machine's two cores; each run is independent
        return list(pool.map(_delivered, jobs))


def knob_table() -> str:
    jobs = [("acn_jpl", w, ("mechanism=offline_optimal",)) for w in WEEKS]
    jobs += [("acn_jpl", w, tuple(o)) for _, o in SETTINGS for w in WEEKS]
    got = iter(_run_all(jobs))
    bound = {w: next(got) for w in WEEKS}
    rows = ["| settings (JPL) | " + " | ".join(f"{w} [kWh] (%)" for w in WEEKS) + " |",
            "| --- |" + " --- |" * len(WEEKS),
            "| `offline_optimal` (knows the real departures) | "
            + " | ".join(f"{bound[w]:,.1f} (100)" for w in WEEKS) + " |"]
    for label, _ in SETTINGS:
        kwh = {w: next(got) for w in WEEKS}
        rows.append(f"| {label} | " + " | ".join(f"{kwh[w]:,.1f} ({100 * kwh[w] / bound[w]:.1f})" for w in WEEKS)
                    + " |")
    return "\n".join(rows)




def calibration_table() -> str:
    """``lagrangian_mpc`` less ``llf`` [kWh] on weeks the results pages do not show, for each
    utility weight ``w`` and time preference: how the ACN scenarios' defaults were chosen. Of
    the pairs never more than ``LLF_TOLERANCE_KWH`` short of ``llf`` on the six
    site-weeks (else of all), the one with the largest total margin; the last line names it."""
    cases = [(site, w) for w in CALIBRATION_WEEKS for site in ("acn_jpl", "acn_caltech")]
    jobs = [(site, w, ("mechanism=llf",)) for site, w in cases]
    grid = [(w, tp) for w in CALIBRATION_W for tp in CALIBRATION_TP]
    jobs += [(site, week, (f"scenario.ev.w={w}", f"scenario.ev.time_preference_c_per_kwh_h={tp}"))
             for w, tp in grid for site, week in cases]
    got = iter(_run_all(jobs))
    llf = {c: next(got) for c in cases}
    names = [f"{site.removeprefix('acn_')} {week}" for site, week in cases]
    rows = ["| w [c/h] | time preference [c/kWh/h] | " + " | ".join(names) + " | worst |",
            "| --- | --- |" + " --- |" * (len(cases) + 1)]
    margins = {}
    for w, tp in grid:
        margin = margins[(w, tp)] = [next(got) - llf[c] for c in cases]
        rows.append(f"| {w:g} | {tp:g} | " + " | ".join(f"{m:+.2f}" for m in margin) + f" | {min(margin):+.2f} |")
    never_short = [k for k, m in margins.items() if min(m) > -LLF_TOLERANCE_KWH] or list(margins)
    w, tp = max(never_short, key=lambda k: sum(margins[k]))
    rows.append(f"\nchosen: w = {w:g} c/h, time preference {tp:g} c/kWh/h (total margin {sum(margins[(w, tp)]):+.2f} "
                f"kWh; {len(never_short)} of {len(grid)} pairs never more than {LLF_TOLERANCE_KWH} kWh short)")
    return "\n".join(rows)


# every week (Monday to Sunday) that the bundled files (2019-05-01 to 2019-08-31) hold whole
ALL_WEEKS = [str(date(2019, 5, 6) + timedelta(days=7 * k)) for k in range(16)]


def all_weeks_table() -> str:
    """``offline_optimal``, ``lagrangian_mpc`` and ``llf`` on every whole week of the bundled months
    of both sites (defaults, announced departures): delivered energy, share of the optimum, and
    ``lagrangian_mpc`` less ``llf``; then ``lagrangian_mpc`` told the real departures
    (``information=actual_departures``); a last row per site counts the weeks at 98 % and at
    ``llf``, and with the real departures at 99.5 %."""
    mechanisms = [("offline_optimal", ("mechanism=offline_optimal",)), ("lagrangian_mpc", ()),
                  ("llf", ("mechanism=llf",)), ("departures", ("information=actual_departures",))]
    sites = ("acn_jpl", "acn_caltech")
    jobs = [(site, w, o) for site in sites for w in ALL_WEEKS for _, o in mechanisms]
    got = iter(_run_all(jobs))
    rows = ["| site | week | `offline_optimal` [kWh] | `lagrangian_mpc` [kWh] (%) | `llf` [kWh] (%) "
            "| `lagrangian_mpc` less `llf` [kWh] | `lagrangian_mpc`, real departures [kWh] (%) |",
            "| --- | --- | --- | --- | --- | --- | --- |"]
    for site in sites:
        at_98 = at_llf = at_995 = 0
        for w in ALL_WEEKS:
            off, mpc, llf, told = (next(got) for _ in mechanisms)
            margin = round(mpc - llf, 2) + 0.0  # + 0.0: an equal delivery reads +0.00, not -0.00
            at_98 += mpc >= 0.98 * off
            at_llf += mpc - llf > -LLF_TOLERANCE_KWH
            at_995 += told >= 0.995 * off
            rows.append(f"| {site} | {w} | {off:,.1f} | {mpc:,.1f} ({100 * mpc / off:.1f}) "
                        f"| {llf:,.1f} ({100 * llf / off:.1f}) | {margin:+.2f} "
                        f"| {told:,.1f} ({100 * told / off:.1f}) |")
        rows.append(f"| {site} | {len(ALL_WEEKS)} weeks | | at 98 %: {at_98} | | at least `llf` (short by under "
                    f"{LLF_TOLERANCE_KWH} kWh): {at_llf} | at 99.5 %: {at_995} |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    import argparse
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calibrate", action="store_true",
                    help="the held-out grid of w and time preference against llf (about a minute)")
    ap.add_argument("--all-weeks", action="store_true",
                    help="every whole week of the bundled months, both sites (about a minute)")
    args = ap.parse_args(argv)
    print(calibration_table() if args.calibrate else all_weeks_table() if args.all_weeks else knob_table())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
