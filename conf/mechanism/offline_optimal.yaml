# Perfect foresight: the whole run solved once (an upper bound of welfare for online mechanisms).
_target_: evsim.mechanisms.offline_optimal.OfflineOptimal
tol: 1.0e-9
max_iter: 60
