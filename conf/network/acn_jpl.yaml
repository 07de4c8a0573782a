# The JPL ACN garage as acnportal publishes it (evsim/network/acn.py): 52 EVSEs at 208 V, a
# 45 kVA transformer for the first floor (two 100 A sub-panels and its main panel) and a 150 kVA
# one for the third and fourth floors (225 A panels), linear per-phase bounds (docs/network.md).
# Sessions sit on their station_id.
name: acn_jpl
root: site
site: acn_jpl
site_options:
  first_transformer_kw: 45.0
  third_fourth_transformer_kw: 150.0
  voltage_v: 208.0
