# @package _global_
# Reproduce the paper's figures and claims, and the real-time-pricing extension:
#   python -m evsim +experiment=paper_figures
defaults:
  - override /scenario: paper

experiment:
  _target_: evsim.studies.paper_figures.run   # the study: run(cfg, out_dir) -> Results (studies/paper_figures.py)
  docs_dir: null                 # null: the run dir only; `make docs` passes docs (regenerates docs/paper_reproduction.*, docs/figures/)
  rho_sweep: [0.04, 0.4, 4.0]    # [c/(kWh^2 h)]: the paper's 0.01, 0.1, 1 per 15-min slot
  energy_scale_sweep: [0.5, 1.0, 1.5]
  real_day:
    scenario: acn_caltech
    date: "2019-07-01"           # a Monday
    duration_h: 24
    price_series: nl_day_ahead_2023
    price_date: "2023-07-03"     # a Monday
    price_tz: Europe/Amsterdam
    mechanisms: [uncontrolled, lagrangian_mpc, centralised]

output:
  figures: false
