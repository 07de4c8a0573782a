# A city's public charging (evsim/network/city.py, docs/network.md): the city's supply (the
# scenario's station limit) over district transformers, each over stations with their own
# feeders; stations of four sizes in turn on feeders of one rating, so the large ones bind first.
name: city
root: grid
site: city
site_options:
  districts: 10                 # district transformers under the supply
  stations_per_district: 10     # stations under each (100 in all)
  evses_per_station: 20         # mean EVSEs a station (0.4, 0.8, 1.2, 1.6 times it in turn)
  district_overbooking: 1.25    # a district's rating / its equal share of the supply
  station_overbooking: 1.3      # a station feeder's rating / its equal share of its district's
