# Chargers on a cellular network: about 100 ms median each way, heavy-tailed (lognormal shape
# 1.0: 1 message in 100 takes about 10x the median), 1 % of messages lost; a reply not in after
# a second is asked for again, three times at most; 10 s to agree on a slot.
name: cellular
clock: simulated
latency: lognormal
latency_ms: 100.0
latency_sigma: 1.0
loss: 0.01
ev_compute_ms: 5.0
dso_compute_ms: 5.0
aggregator_compute_ms: 2.0
deadline_s: 10.0
timeout_ms: 1000.0
retries: 3
