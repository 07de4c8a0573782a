# The station limit alone (scenario.dso.p_l_max_kw): no node below it, today's model.
name: single
root: site
nodes: []
