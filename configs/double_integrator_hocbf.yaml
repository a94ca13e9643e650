# Double integrator p' = v, v' = u, |u| <= 1, position limit p <= 1 given as the relative-degree-2
# barrier h = 1 - p (Lgh = 0) through a high-order CBF (Xiao and Belta): psi_0 = h,
# psi_1 = psi_0' + 0.5 psi_0 = -v + 0.5 (1 - p); the QP constrains psi_1 with alpha(r) = r.
# The built-in `double_integrator` is the same barrier (its exponential CBF uses the same chain).
# Analytic constants over |v| <= 2 (see safefilter/builtins.py, double_integrator_scenario):
# L_iota = k + alpha sqrt(1 + k^2) = 1.6180 (1.6181 rounded up), F = sqrt(2^2 + 1^2) = 2.2361,
# direct trigger L = sqrt(k^2 + (k + 1)^2) = 1.58114 (1.5812 rounded up).
# The margin d = 0.1 costs d / (alpha k) = 0.2 of the limit: p settles toward 0.8, not 1.
name: double-integrator-hocbf
description: Position limit of a double integrator as a relative-degree-2 barrier (HOCBF).
system:
  type: expression
  states: [p, v]
  inputs: [u]
  f: ["v", "0"]
  g: [["0"], ["1"]]
  u_min: [-1]
  u_max: [1]
barrier:
  h: "1 - p"
  relative_degree: 2
  alpha_chain: [{type: linear, gain: 0.5}]
controller:
  nominal: ["-(p - 2) - 1.5*v"]
  filter: {alpha: {type: linear, gain: 1.0}, margin: 0.1}
issf:
  d: margin
  iota: {type: linear, gain: 1.6181}
  F: 2.2361
triggers:
  - {label: strong, type: strong, sigma: 0.5}
  - {label: direct, type: direct, sigma: 0.5, lipschitz: 1.5812}
  - {label: self, type: self, sigma: 0.5, lipschitz: 1.5812}
  - {label: periodic-miet, type: periodic, period: miet}
simulation:
  x0: [0.0, 0.0]
  t_final: 10.0
compare:
  periodic:
    guaranteed: true
  pareto:   # the Pareto picture: one parameter per family, periodic resampling as a curve
    strong: {sigma: [0.9]}
    direct: {max_interval: [0.5, 2.0]}
    periodic: {count: 3}
output: runs/double-integrator-hocbf
