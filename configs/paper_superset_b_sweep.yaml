# The superset trigger of Corollary 1 on the paper's counterexample (Taylor, Ong, Cortes, Ames
# 2021, eq. cex), swept over the superset shift b: the trade-off stated after Corollary 1.
# A larger b gives a larger MIET bound sigma d_b / (L_iota F) with d_b = -alpha(-b) = b, hence
# fewer QP solves, at the price of a larger set C_b = {h >= -b} being all that is guaranteed.
# Scenario copied from paper_counterexample.yaml: x0 = (0.5, 0), sigma = 0.5, iota(s) = 16 s,
# alpha(r) = r, beta = alpha, F = 3.61 (the bound of |f + g k| on |x| <= 2), t = 6.769 s.
# The naive trigger is left out (about 1 s per run, and no MIET to sweep); periodic resampling
# at the superset trigger's MIET bound (period: miet) is the guaranteed baseline of each case.
name: paper-superset-b-sweep
description: >
  Superset trigger on the paper's counterexample for b = 0.05 ... 1: MIET bound, observed
  interevent times and QP solves as b grows, against periodic resampling at the MIET bound.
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
  - {label: superset, type: superset, sigma: 0.5, b: 0.5, beta: {type: linear, gain: 1.0}}
  - {label: periodic-miet, type: periodic, period: miet}
simulation:
  x0: [0.5, 0.0]
  t_final: 6.769
  max_events: 20000
sweep:
  values:
    triggers.superset.b: [0.05, 0.1, 0.2, 0.3, 0.5, 0.75, 1.0]
output: runs/paper-superset-b-sweep
