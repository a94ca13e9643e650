# Adaptive cruise control (Ames, Grizzle, Tabuada, CDC 2014): the built-in `adaptive_cruise_control`.
# m = 1650 kg, Fr = 0.1 + 5 v + 0.25 v^2 N, lead at v0 = 13.89 m/s, desired vd = 24 m/s, T_h = 1.8 s,
# |F_w| <= 0.3 m g. Input in units of acceleration (u = F_w / m; `input: force` with W = 1/m^2 gives
# the same QP). Barrier h = z - T_h v (`barrier: braking` for the braking-distance variant).
# Filter alpha(r) = r, margin d = 1 m/s. Analytic constants over v in [0, 30] m/s (see the
# scenario's sources in results.json): L_iota = 3.0537, F = 16.419;
# strong MIET = 0.5 * 1 / (3.0537 * 16.419) = 9.97e-3 s.
# Direct trigger: L = |(T_h Fr'/m - 1 - T_h, 1)| <= 2.96808 over the same region (beta = alpha);
# 2.969 is that bound rounded up. Direct MIET = 0.5 * 1 / (2.969 * 16.419) = 1.026e-2 s.
# `direct` alone holds one input for seconds (it only watches safety: the car brakes, then
# keeps braking, since braking never threatens h); `direct-capped` adds max_interval: 0.5 s.
name: acc
description: >
  Adaptive cruise control: strong, direct (with and without max_interval), self-triggered and
  periodic resampling at the MIET bound and at a tuned period.
system:
  type: adaptive_cruise_control
  params: {barrier: headway, input: acceleration}
triggers:
  - {label: strong, type: strong, sigma: 0.5}
  - {label: direct, type: direct, sigma: 0.5, lipschitz: 2.969}
  - {label: direct-capped, type: direct, sigma: 0.5, lipschitz: 2.969, max_interval: 0.5}
  - {label: self, type: self, sigma: 0.5, lipschitz: 2.969}
  - {label: periodic-miet, type: periodic, period: miet}
  - {label: periodic-0.5, type: periodic, period: 0.5}
simulation:
  t_final: 20.0
  max_events: 200000
compare:
  periodic:
    guaranteed: true
    tuned: {low: 0.01, high: 5.0, rtol: 0.02}
  hold_error: true
  pareto:   # the Pareto picture: one parameter per family, periodic resampling as a curve
    strong: {sigma: [0.3, 0.9]}
    direct-capped: {max_interval: [0.2, 1.0, 2.0]}
    periodic: {count: 4}
output: runs/acc
