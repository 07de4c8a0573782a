# A site's local network: a few milliseconds each way with some jitter, no loss; the agents
# answer in a millisecond, the aggregator computes each message in two.
name: lan
clock: simulated
latency: lognormal
latency_ms: 2.0
latency_sigma: 0.3
loss: 0.0
ev_compute_ms: 1.0
dso_compute_ms: 1.0
aggregator_compute_ms: 2.0
deadline_s: 60.0
timeout_ms: 100.0
retries: 3
