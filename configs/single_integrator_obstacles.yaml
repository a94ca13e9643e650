# Planar single integrator x' = u, |u_i| <= 1, among three disks: the built-in `single_integrator`.
# One barrier (one QP row) per disk, h_j = |x - c_j|^2 - r_j^2; obstacles (2, 0.3) r 0.8,
# (4, -0.5) r 0.6, (3.2, 1.8) r 0.5; from (0, 0) to the goal (6, 0), nominal u = -(x - goal).
# Filter alpha(r) = r, margin d = 0.2. Analytic constants over x in [-1, 7] x [-3, 3], per barrier:
# L_iota_j = 2 sqrt(2) u_max + 2 D_j = 14.810, 15.035, 15.585 (D_j = max |x - c_j|), F = sqrt(2);
# strong MIET = min_j 0.5 * 0.2 / (L_iota_j F) = 4.537e-3 s.
# Direct: L = max_j 2 sqrt(2) + 2 D_j = 15.5846 (15.585 rounded up).
# `direct` alone solves once: the input held from x0 never threatens a barrier, so the robot
# drifts off and never reaches the goal; the capped versions re-solve at least every 0.5 s.
name: single-integrator-obstacles
description: Single integrator among three disk obstacles (three barriers, a real QP).
system:
  type: single_integrator
triggers:
  - {label: strong, type: strong, sigma: 0.5}
  - {label: direct, type: direct, sigma: 0.5, lipschitz: 15.585}
  - {label: direct-capped, type: direct, sigma: 0.5, lipschitz: 15.585, max_interval: 0.5}
  - label: capped
    type: any_of
    members:
      - {type: direct, sigma: 0.5, lipschitz: 15.585}
      - {type: periodic, period: 0.2}
  - {label: self, type: self, sigma: 0.5, lipschitz: 15.585}
  - {label: periodic-miet, type: periodic, period: miet}
simulation:
  t_final: 10.0
compare:
  periodic:
    guaranteed: true
    tuned: {low: 0.005, high: 2.0, rtol: 0.02}
  hold_error: true
  pareto:   # the Pareto picture: one parameter per family, periodic resampling as a curve
    strong: {sigma: [0.9]}
    direct-capped: {max_interval: [1.0, 2.0]}
    periodic: {count: 3}
output: runs/single-integrator-obstacles
