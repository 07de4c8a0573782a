# evsim's top-level config. Choose groups on the command line:
#   python -m evsim mechanism=uncontrolled scenario=workplace_day scenario.n_sessions=1000
defaults:
  - evsim_schema
  - network: single          # the limits below the station's: single | feeders | acn_caltech | acn_jpl | city
  - scenario: paper          # (after network: a scenario may choose its network, as city does)
  - mechanism: lagrangian_mpc
  - information: announced   # what the market is told of departures and the horizon (conf/information/)
  - comms: ideal             # how the agents talk: ideal (at once) | lan | cellular (conf/comms/, docs/comms.md)
  - _self_

seed: 0

market:
  initial_price_c_per_kwh: 16.0
  on_solver_failure: fallback # fallback (documented, counted) | stop (clear error)

output:
  figures: true
  progress: auto              # auto (bar on a terminal) | always | never
  ev_slots: true              # write ev_slots.parquet (one row per charging EV and slot)
  checkpoint_s: 60            # write the frames computed so far every this many seconds of wall time (0: never)

hydra:
  job:
    name: evsim
    chdir: false
  callbacks:
    sweep_guard:   # a sweep never writes over runs; a failed job makes it exit 1 (evsim/sweeps.py)
      _target_: evsim.sweeps.SweepGuard
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}   # microseconds: two runs started together never share one
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
    subdir: ${hydra.job.num}
