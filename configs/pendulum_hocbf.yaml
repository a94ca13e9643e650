# Pendulum-v1's model (g = 10, m = l = 1, theta = 0 upright): theta' = omega,
# omega' = 15 sin(theta) + 3 u, |u| <= 2, with the angle limit |theta| <= 0.3 given as two
# relative-degree-2 barriers 0.3 -+ theta (Lgh = 0) through high-order CBFs (Xiao and Belta):
# psi_0 = h, psi_1 = psi_0' + k psi_0 with k = 1; the QP constrains psi_1 with alpha(r) = r.
# No barrier is derived by hand: the chain and its gradients are built symbolically.
# Analytic constants over P = {|theta| <= 0.3, psi_1 >= 0} (as in experiments/gym_pendulum.py):
# L_iota = sqrt(15^2 + k^2) + alpha sqrt(1 + k^2) = 16.4475 (rounded up),
# F = sqrt((2 k 0.3)^2 + (15 sin(0.3) + 6)^2) = 10.4502 (rounded up).
# The direct trigger's Lipschitz constant is estimated (not certified) over the same box.
name: pendulum-hocbf
description: Angle limit of an inverted pendulum as two relative-degree-2 barriers (HOCBF).
system:
  type: expression
  states: [theta, omega]
  inputs: [u]
  f: ["omega", "15*sin(theta)"]
  g: [["0"], ["3"]]
  u_min: [-2]
  u_max: [2]
barrier:
  h: ["0.3 - theta", "0.3 + theta"]
  names: [upper, lower]
  relative_degree: 2
  alpha_chain: [{type: linear, gain: 1.0}]
controller:
  nominal: ["2 - 4*theta"]
  filter: {alpha: {type: linear, gain: 1.0}, margin: 0.1}
issf:
  d: margin
  iota: {type: linear, gain: 16.4475}
  F: 10.4502
  estimate:
    box: {low: [-0.3, -0.6], high: [0.3, 0.6]}
    samples: 2000
    seed: 0
triggers:
  - {label: strong, type: strong, sigma: 0.5}
  - {label: direct, type: direct, sigma: 0.5, lipschitz: estimate}
  - {label: strong-sampled, type: strong, sigma: 0.5, sample_period: 0.0002}
  - {label: periodic-miet, type: periodic, period: miet}
simulation:
  x0: [0.0, 0.0]
  t_final: 5.0
compare:
  periodic:
    guaranteed: true
output: runs/pendulum-hocbf
