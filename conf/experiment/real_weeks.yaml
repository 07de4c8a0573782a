# @package _global_
# Every mechanism on real ACN-Data weeks of both sites, announced departures (docs/real_weeks.md):
#   python -m evsim +experiment=real_weeks
defaults:
  - override /scenario: acn_jpl

experiment:
  _target_: evsim.studies.real_weeks.run   # the study: run(cfg, out_dir) -> Results (studies/real_weeks.py)
  docs_dir: null                 # null: the run dir only; `make docs` passes docs
  n_days: 7
  weeks:
    - {site: acn_jpl, date: "2019-06-03"}
    - {site: acn_jpl, date: "2019-07-22"}
    - {site: acn_jpl, date: "2019-08-05"}
    - {site: acn_caltech, date: "2019-06-03"}
    - {site: acn_caltech, date: "2019-07-01"}
    - {site: acn_caltech, date: "2019-08-05"}
  mechanisms: [offline_optimal, lagrangian_mpc, llf, edf, round_robin, uncontrolled]
  information: [actual_departures, known_arrivals]   # lagrangian_mpc told more, beside (information=...)
  n_jobs: null                   # runs at a time (null: one a core)

output:
  figures: false
