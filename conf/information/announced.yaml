# what the market is told (evsim.information, docs/departures.md): the announced departures,
# corrected by a departure model learned from the sessions that ended; overstays re-estimated
_target_: evsim.information.AnnouncedDepartures
horizon: latest_departure   # paper method 2; "fixed" = method 1 with horizon_h
horizon_h: 24               # H for "fixed"; an upper bound for "latest_departure" [h]
departure_risk: early_value # early_value: a kWh sooner is worth the unmet energy it avoids | none: trust the announcements
departure_stay_bins_h: [2, 4, 6, 8, 10]   # the departure model's announced-stay bins [h]; []: one pooled history
