# The four-tank example of configs/four_tank.yaml under the uncertainty of issue 13 (not in
# the paper): a random switching signal (dwell times uniform in 50-300 s), band-limited noise
# added to the paper's matched disturbance and the sum clipped to the bound of Assumption A2,
# and the simulated models A^a perturbed by 5 % (||E^a|| = 0.05 ||A^a||; the controller keeps
# the nominal Table I models). Every random element is drawn from `seed` (its own stream of
# SeedSequence(seed): see docs/paper-notes.md, "Uncertainty"); another seed gives another
# realisation, the same seed the same trace bit for bit.
name: four_tank_uncertain
seed: 1

plant:
  kind: four_tank
  S: 0.06                                   # m^2, cross section of every tank
  a: [1.31e-4, 1.51e-4, 9.27e-5, 8.82e-5]   # m^2, discharge areas a_1..a_4
  g: 9.81                                   # m/s^2
  gamma: [0.3, 0.4]                         # valve ratios gamma_a, gamma_b
  flow_unit: m3/h
  operating_points:                         # Table I; A^alpha uses h_s1..h_s4 of its row
    - {h_lin: [0.42, 0.47], q_lin: [1.48, 1.52], h_s: [0.42, 0.47, 0.42, 0.47], q_s: [1.48, 1.52]}
    - {h_lin: [0.29, 0.33], q_lin: [1.24, 1.28], h_s: [0.29, 0.33, 0.29, 0.33], q_s: [1.24, 1.28]}
    - {h_lin: [0.86, 0.57], q_lin: [1.04, 2.69], h_s: [0.86, 0.57, 0.85, 0.57], q_s: [1.04, 2.69]}
    - {h_lin: [0.65, 0.66], q_lin: [1.63, 2.0], h_s: [0.65, 0.66, 0.65, 0.66], q_s: [1.62, 2.0]}
  mismatch: {relative: 0.05}                # simulated A^a + E^a, ||E^a||_2 = 0.05 ||A^a||_2

x0: [0.032, 0.033, 0.032, 0.033]            # violates model 3's box on tanks 1 and 3 (NOTES.md)

disturbance:                                # matched, in input units (m^3/h)
  expr:
    - "0.2*sin(pi/8*cos(3*pi*t) + pi/7*sin(5*pi*t) + 0.04)"
    - "-0.2*cos(pi/8*cos(4*pi*t) + pi/9*cos(3*pi*t) - 0.03)"
  gamma: 0.0
  delta: 0.24                               # the paper's bound
  noise:                                    # added to phi at every fine step
    kind: band_limited                      # white noise through a first-order low-pass
    std: 0.02                               # m^3/h, stationary std of each component
    bandwidth: 0.5                          # Hz, cutoff of the low-pass
    clip_to_delta: true                     # phi (expression + noise) clipped to ||phi|| <= delta

switching:                                  # alpha(t) drawn from the seed
  random:
    dwell: [50, 300]                        # s, each dwell time uniform in [50, 300]
    models: [1, 2, 3, 4]                    # the next model: uniform among the others
    first: 1

ism:
  enabled: true
  gain: 3.51                                # Proposition 2 gives 3.5155 (see mmctl info)
  offset: 0.24
  beta_max: 0.74                            # beta_bar of the paper

mpc:
  Np: 6
  Ts: 15.0
  Q: 1.0                                    # Q^alpha = I_4
  R: 0.01                                   # R^alpha = 0.01 I_2
  # (0.012 - 0.06 h_s) <= x <= (0.072 - 0.06 h_s), per model, with its own h_s row
  x_bounds:
    - {lower: [-0.0132, -0.0162, -0.0132, -0.0162], upper: [0.0468, 0.0438, 0.0468, 0.0438]}
    - {lower: [-0.0054, -0.0078, -0.0054, -0.0078], upper: [0.0546, 0.0522, 0.0546, 0.0522]}
    - {lower: [-0.0396, -0.0222, -0.0390, -0.0222], upper: [0.0204, 0.0378, 0.0210, 0.0378]}
    - {lower: [-0.0270, -0.0276, -0.0270, -0.0276], upper: [0.0330, 0.0324, 0.0330, 0.0324]}
  # u = q - q_s with 0 <= q <= [3.26, 4]: the intersection over the four rows of Table I
  u_bounds: {lower: [-1.04, -1.28], upper: [1.64, 1.31]}
  # the paper's printed box -q_s/2 <= u0 <= [3.26, 4]/2 - q_s/2, one per model; u0 is common,
  # so mmctl uses their intersection. Remove this key to derive U0 from u_bounds by (11).
  u0_bounds:
    - {lower: [-0.74, -0.76], upper: [0.89, 1.24]}
    - {lower: [-0.62, -0.64], upper: [1.01, 1.36]}
    - {lower: [-0.52, -1.345], upper: [1.11, 0.655]}
    - {lower: [-0.81, -1.0], upper: [0.82, 1.0]}
  cost_discretization: exact                # exact ZOH (Van Loan); "paper" = Ts*Gamma of (24)
  terminal: care                            # P^alpha from the continuous ARE, as in the paper
  formulation: reduced                      # (n-m)N+m = 10 states instead of nN = 16

simulation:
  duration: 1200.0                          # s; |x| < 1e-4 well before the end
  step: 0.001                               # s, fine step tau_i of the ISM
  record_every: 100                         # keep one fine step in 100 (0.1 s) in traces.h5
