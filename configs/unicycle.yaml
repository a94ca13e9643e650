# Unicycle at v = 1 m/s, |omega| <= 3 rad/s, passing a disk obstacle at (5, 4) of radius 2,
# from (0, 5, 0) toward the goal (12, 0): the built-in `unicycle`.
# Relative degree: omega does not enter p', so the barrier is on the look-ahead point
# q = p + l (cos th, sin th), l = 0.5: h = |q - c|^2 - (r + l)^2, Lgh = 2 l (q - c).e_perp.
# h >= 0 keeps the robot itself outside the disk (|p - c| >= |q - c| - l >= r).
# Filter alpha(r) = r, margin d = 0.5. Analytic constants over p in [-1, 13] x [-2, 8]:
# L_iota = 77.599, F = sqrt(1 + 9) = 3.1623; strong MIET = 0.5 * 0.5 / (77.599 * 3.1623) = 1.019e-3 s.
# Direct trigger: L <= 69.0339 (derivation in the scenario's docstring); 69.04 rounded up.
name: unicycle
description: Unicycle past a disk obstacle with a look-ahead CBF.
system:
  type: unicycle
triggers:
  - {label: strong, type: strong, sigma: 0.5}
  - {label: direct, type: direct, sigma: 0.5, lipschitz: 69.04}
  - {label: direct-capped, type: direct, sigma: 0.5, lipschitz: 69.04, max_interval: 0.5}
  - {label: self, type: self, sigma: 0.5, lipschitz: 69.04}
  - {label: periodic-miet, type: periodic, period: miet}
simulation:
  t_final: 16.0
  max_events: 200000
compare:
  periodic:
    guaranteed: true
    tuned: {low: 0.005, high: 2.0, rtol: 0.02}
  hold_error: true
  pareto:   # the Pareto picture: one parameter per family, periodic resampling as a curve
    direct-capped: {max_interval: [0.2, 1.0, 2.0]}
    periodic: {count: 3}
output: runs/unicycle
