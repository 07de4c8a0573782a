# @package _global_
# An incentive audit (docs/misreport.md): each mechanism on the composed scenario (the paper's)
# as the data say, and again with one sampled driver's report changed at a time:
#   python -m evsim +experiment=misreport [scenario=acn_jpl_week experiment.sample=10 experiment.page=misreport_acn_week]
experiment:
  _target_: evsim.studies.misreport.run   # studies/misreport.py
  docs_dir: null                 # null: the run dir only; `make docs` passes docs
  page: misreport                # the files' name: <page>.md, <page>.csv, figures/<page>.png
  mechanisms: [lagrangian_mpc, centralised, llf, edf, round_robin]
  sample: 50                     # sessions audited (all of them where there are fewer)
  sample_seed: 0                 # draws the sample
  reports:                       # each a change of one driver's report (scenario.report)
    - {departure_shift_h: -2, request_factor: 1}
    - {departure_shift_h: -1, request_factor: 1}
    - {departure_shift_h: 1, request_factor: 1}
    - {departure_shift_h: 2, request_factor: 1}
    - {departure_shift_h: 0, request_factor: 0.5}
    - {departure_shift_h: 0, request_factor: 1.5}
  launcher: pool                 # pool: evsim's study pool, n_jobs at a time | a Hydra launcher: basic,
                                 # joblib, ray, submitit_local, submitit_slurm (its plugin installed)
  n_jobs: null                   # pool: runs at a time (null: one a core)

output:
  figures: false
