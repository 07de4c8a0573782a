# llf (docs/mechanisms.md): a peer's baseline, the station limit shared in a fixed rule, no market
_target_: evsim.mechanisms.baselines.LeastLaxityFirst
