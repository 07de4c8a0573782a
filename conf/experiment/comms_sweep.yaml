# @package _global_
# The negotiation over a network (docs/comms_sweep.md): the composed mechanism on the composed
# scenario (the paper's) and on a workplace day, its messages on the simulated clock of the
# `comms` preset below over a grid of median latency x loss x deadline, against comms=ideal:
#   python -m evsim +experiment=comms_sweep [experiment.workplace_sessions=0] [mechanism=llf]
experiment:
  _target_: evsim.studies.comms_sweep.run   # studies/comms_sweep.py
  docs_dir: null                 # null: the run dir only; `make docs` passes docs
  comms: cellular                # the preset whose latency, loss and deadline the grid sets
  latency_ms: [5, 50, 200]       # median one-way latency [ms]
  loss: [0.0, 0.01, 0.1]         # share of messages lost
  deadline_s: [1, 5, 30]         # the negotiation's time [s]
  workplace_sessions: 1000       # the second world's sessions (0: the composed scenario only)
  n_jobs: null                   # runs at a time (null: one a core)

output:
  figures: false
