# Double integrator p' = v, v' = u, |u| <= 1, position limit p <= 1: the built-in `double_integrator`.
# h0 = 1 - p has relative degree 2; the filter uses the exponential CBF h = k (1 - p) - v, k = 0.5
# (relative degree 1), h >= 0 keeps h0 >= 0. Nominal: PD toward p = 2 (beyond the limit).
# Filter alpha(r) = r, margin d = 0.1. Analytic constants over |v| <= 2:
# L_iota = k + sqrt(1 + k^2) = 1.618 (global), F = sqrt(2^2 + 1^2) = 2.236;
# strong MIET = 0.5 * 0.1 / (1.618 * 2.236) = 1.382e-2 s.
# Direct trigger: L = sqrt(k^2 + (k + 1)^2) = 1.58114 exactly (1.5812 rounded up);
# `direct-est` estimates it by sampling instead (estimated, not certified).
name: double-integrator
description: Double integrator with a position limit through an exponential CBF.
system:
  type: double_integrator
issf:
  estimate:
    region: safe_set
    box: {low: [-1.0, -2.0], high: [1.0, 2.0]}
    error_max: 0.2
    samples: 4000
    seed: 0
    safety_factor: 1.2
triggers:
  - {label: strong, type: strong, sigma: 0.5}
  - {label: direct, type: direct, sigma: 0.5, lipschitz: 1.5812}
  - {label: direct-est, type: direct, sigma: 0.5, lipschitz: estimate}
  - {label: direct-capped, type: direct, sigma: 0.5, lipschitz: 1.5812, max_interval: 0.5}
  - {label: self, type: self, sigma: 0.5, lipschitz: 1.5812}
  - {label: periodic-miet, type: periodic, period: miet}
simulation:
  t_final: 10.0
compare:
  periodic:
    guaranteed: true
    tuned: {low: 0.01, high: 5.0, rtol: 0.02}
  hold_error: true
  pareto:   # the Pareto picture: one parameter per family, periodic resampling as a curve
    strong: {sigma: [0.9]}
    direct-capped: {max_interval: [0.2, 2.0]}
    periodic: {count: 3}
output: runs/double-integrator
