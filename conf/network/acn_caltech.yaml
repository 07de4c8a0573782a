# The Caltech ACN garage as acnportal publishes it (evsim/network/acn.py): 54 EVSEs at 208 V on
# three phase pairs, two 80 A pods, a 150 kVA delta-wye transformer (its primary and secondary
# line currents), linear per-phase bounds (docs/network.md). Sessions sit on their station_id.
name: acn_caltech
root: site
site: acn_caltech
site_options:
  transformer_kw: 150.0
  voltage_v: 208.0
  pod_a: 80.0
