# Inverted pendulum m = l = 1, g = 9.81, damping 0.01, |u| <= 7: the built-in `inverted_pendulum`.
# Angle limit |theta| <= pi/6 by two exponential CBFs (two QP rows):
#   h_upper = k (theta_max - theta) - omega,  h_lower = k (theta_max + theta) + omega,  k = 1.
# The QP is feasible on P = {|theta| <= theta_max, h_upper, h_lower >= 0} under |u| <= 7
# (checked by the factory: the boundary needs at most g sin(pi/6) + d = 5.16 < 7).
# Nominal: feedback-linearising PD toward theta = 0.8 rad, beyond the limit.
# Filter alpha(r) = r, margin d = 0.25. Analytic constants: L_iota = sqrt(g^2 + (k - b)^2)
# + sqrt(1 + k^2) = 11.274 (global), F = 11.961 on P; strong MIET = 0.5*0.25/(11.274*11.961)
# = 9.27e-4 s. Direct: L = sqrt((g + k)^2 + (k - b + 1)^2) = 10.99164 (10.992 rounded up).
name: inverted-pendulum
description: Inverted pendulum with an angle limit by two exponential CBFs.
system:
  type: inverted_pendulum
triggers:
  - {label: strong, type: strong, sigma: 0.5}
  - {label: direct, type: direct, sigma: 0.5, lipschitz: 10.992}
  - {label: direct-capped, type: direct, sigma: 0.5, lipschitz: 10.992, max_interval: 0.5}
  - {label: self, type: self, sigma: 0.5, lipschitz: 10.992}
  - {label: periodic-miet, type: periodic, period: miet}
simulation:
  t_final: 10.0
  max_events: 200000
compare:
  periodic:
    guaranteed: true
    tuned: {low: 0.005, high: 2.0, rtol: 0.02}
  hold_error: true
  pareto:   # the Pareto picture: one parameter per family, periodic resampling as a curve
    strong: {sigma: [0.3, 0.9]}
    direct-capped: {max_interval: [0.2, 1.0]}
    periodic: {count: 3}
output: runs/inverted-pendulum
