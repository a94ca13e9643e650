# The paper's counterexample with an asymmetric beta (issue 11, item 4).
# Theorem 1 needs beta >= alpha on all of R (Assumption 4). Within one odd family that forces
# beta = alpha: beta(r) = c r with c > 1 lies below alpha(r) = r for r < 0. An asymmetric class-K
# function, {type: linear, gain: c, gain_negative: 1.0} (c r above 0, r below), satisfies
# beta >= alpha with beta != alpha, and the strong/superset trigger
#   iota(|e|) = beta(h_b) - alpha_b(h_b) + sigma d_b = (c - 1) h_b + sigma b    (h_b >= 0)
# then allows a larger error while the state is deep inside the set.
# Measured (safefilter run configs/paper_asymmetric_beta.yaml; same b = 0.5, F = 3.61, MIET bound
# 4.33e-3 s for both):
#   superset, beta = alpha:                     385 solves, first interevent 0.0291 s, min 0.01565 s
#   superset, beta gain 1.2047 (negative 1.0):  252 solves, first interevent 0.0583 s, min 0.0221 s
#   superset, beta gain 2.0 (negative 1.0):     111 solves, first interevent 0.1666 s, min 0.0471 s
# The paper's Fig. 2 first superset interevent time, 0.0583 s, is reproduced by a one-parameter
# family, (c - 1)(h(x0) + b) + sigma b = 0.5035 with h(x0) = 0.75: b = 1.0071 with beta = alpha,
# b = 0.5 with c = 1.2047 (this file), b = 0.25 with c = 1.3828. F does not enter any interevent
# time, only the MIET bound, so Fig. 2 cannot determine F; the plateau (smallest interevent time:
# 0.0315, 0.0221, 0.0139 s for the three) would separate b from beta.
name: paper-asymmetric-beta
description: >
  Superset trigger on the paper's counterexample with beta = alpha against asymmetric betas
  (beta >= alpha on all of R, beta != alpha).
system:
  type: expression
  states: [x1, x2]
  inputs: [u]
  f: ["x2", "-x1"]
  g: [["x1"], ["x2"]]
barrier:
  h: "1 - x1**2 - x2**2"
controller:
  nominal: ["(1 - x1**2 - x2**2)/2"]
issf:
  alpha: {type: linear, gain: 1.0}
  iota: {type: linear, gain: 16.0}
  d: 0.0
  F: 3.61
triggers:
  - {label: superset, type: superset, sigma: 0.5, b: 0.5, beta: {type: linear, gain: 1.0}}
  - label: superset-fig2
    type: superset
    sigma: 0.5
    b: 0.5
    beta: {type: linear, gain: 1.2047, gain_negative: 1.0}
  - label: superset-beta2
    type: superset
    sigma: 0.5
    b: 0.5
    beta: {type: linear, gain: 2.0, gain_negative: 1.0}
  - {label: periodic-miet, type: periodic, period: miet}
simulation:
  x0: [0.5, 0.0]
  t_final: 6.769
  max_events: 20000
compare:
  periodic:
    guaranteed: true
  pareto:   # the Pareto picture: one parameter per family, periodic resampling as a curve
    superset: {sigma: [0.3, 0.9]}
    periodic: {count: 3}
output: runs/paper-asymmetric-beta
