# The paper's counterexample (Taylor, Ong, Cortes, Ames 2021, eq. cex) and its figures.
# Parameters from ../shared/paper/README.md: x0 = (0.5, 0), sigma = 0.5, iota(s) = 16 s
# (2 r^3 with r = 2), alpha(r) = r, naive trigger run to t = 6.769 s.
# The paper does not state b, beta or F of its superset trigger; our choice:
#   b = 0.5, beta = alpha (linear, gain 1), F = 3.61 = r sqrt(1 + ((r^2-1)/2)^2) with r = 2,
#   the bound of |f(x) + g(x) k(x+e)| on |x| <= 2, the region on which iota = 16 s holds.
# MIET bound of the superset trigger: sigma d_b / (L_iota F) = 0.5 * 0.5 / (16 * 3.61) = 4.33e-3 s.
name: paper-counterexample
description: >
  Counterexample of Lemma 1 (the naive trigger has no MIET) against the superset
  trigger of Corollary 1, with periodic resampling at the superset trigger's MIET bound.
system:
  type: expression
  states: [x1, x2]
  inputs: [u]
  f: ["x2", "-x1"]
  g: [["x1"], ["x2"]]
barrier:
  h: "1 - x1**2 - x2**2"
controller:
  nominal: ["(1 - x1**2 - x2**2)/2"]   # k(x) = h(x)/2 is itself safe: no QP filter
issf:
  alpha: {type: linear, gain: 1.0}
  iota: {type: linear, gain: 16.0}
  d: 0.0
  F: 3.61
triggers:
  - {label: naive, type: naive, sigma: 0.5}
  - {label: superset, type: superset, sigma: 0.5, b: 0.5, beta: {type: linear, gain: 1.0}}
  - {label: periodic-miet, type: periodic, period: miet}
simulation:
  x0: [0.5, 0.0]
  t_final: 6.769
  max_events: 20000
compare:
  periodic:
    guaranteed: true
    tuned: {low: 0.001, high: 2.0, rtol: 0.02}
  pareto:   # the Pareto picture: one parameter per family, periodic resampling as a curve
    superset: {b: [0.25, 1.0]}
    periodic: {count: 3}
output: runs/paper-counterexample
