# Region-based event triggering (Xiao, Belta and Cassandras, arXiv 2103.15874) on the built-in
# `single_integrator`: x' = u, |u_i| <= 1, three disk obstacles, goal (6, 0), filter alpha(r) = r,
# margin d = 0.2; analytic constants over x in [-1, 7] x [-3, 3]: iota_j(s) = L_j s with
# L_j = 14.810, 15.035, 15.585 and F = sqrt(2) (see configs/single_integrator_obstacles.yaml).
# `region` with radius r: at each event the QP row j is tightened by iota_j(r) (margin
# 0.2 + L_j r), so the CBF condition holds on the whole ball |x - x_i| <= r; the next event is
# when the state leaves the ball. Safe by construction, MIET r / F:
#   r = 0.02: 0.01414 s (tightening 0.30 to 0.31)     r = 0.05: 0.03536 s (0.74 to 0.78)
#   r = 0.1:  0.07071 s (tightening 1.48 to 1.56)
# `compare.periodic.guaranteed` runs periodic resampling at each trigger's own bound (r / F for
# the region triggers); `periodic-miet` is at the strong/direct bound, 4.54e-3 s.
# `direct+drift`: the direct trigger (alone it solves once and starves the nominal controller)
# with a performance-aware drift trigger, |u_i - k(x)| >= 0.1, checked every 0.01 s.
name: single-integrator-region
description: Region-based event triggering against the strong, direct and periodic triggers.
system:
  type: single_integrator
triggers:
  - {label: region-0.02, type: region, radius: 0.02}
  - {label: region-0.05, type: region, radius: 0.05}
  - {label: region-0.1, type: region, radius: 0.1}
  - {label: strong, type: strong, sigma: 0.5}
  - {label: direct, type: direct, sigma: 0.5, lipschitz: 15.585}
  - label: direct+drift
    type: any_of
    members:
      - {type: direct, sigma: 0.5, lipschitz: 15.585}
      - {type: drift, epsilon: 0.1, check_period: 0.01}
  - {label: periodic-miet, type: periodic, period: miet}
simulation:
  t_final: 10.0
compare:
  periodic:
    guaranteed: true
    tuned: {low: 0.005, high: 2.0, rtol: 0.02}
  hold_error: true
output: runs/single-integrator-region
