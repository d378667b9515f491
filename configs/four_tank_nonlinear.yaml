# The four-tank example of Section IV on the PHYSICAL plant: the closed loop integrates the
# nonlinear tank equations (Torricelli outflows, pump flows saturated to [0, q_max], levels
# kept >= 0), while the controller still uses the four linear models of Table I.
# x = h - h_ref and u = q - q_s are deviations from operating point 4 (the nominal point of the
# benchmark the paper takes its data from). Table I's rows are not exact equilibria of these
# equations with the printed parameters; reference_levels: equilibrium takes h_ref = the levels
# at which q_s holds the plant at rest (row 4: within 0.015 m of the table). With
# reference_levels: table the unmatched part of the drift at x = 0 leaves an offset
# (docs/results.md).
name: four_tank_nonlinear
seed: 0

plant:
  kind: four_tank
  S: 0.06                                   # m^2, cross section of every tank
  a: [1.31e-4, 1.51e-4, 9.27e-5, 8.82e-5]   # m^2, discharge areas a_1..a_4
  g: 9.81                                   # m/s^2
  gamma: [0.3, 0.4]                         # valve ratios gamma_a, gamma_b
  flow_unit: m3/h
  simulate: nonlinear                       # integrate the tank equations, not the models
  reference: 4                              # operating point of the deviation variables
  reference_levels: equilibrium             # h_ref: equilibrium levels for q_s of that row
  q_max: [3.26, 4.0]                        # pump limits, m^3/h (flows saturated to [0, q_max])
  operating_points:                         # Table I; A^alpha uses h_s1..h_s4 of its row
    - {h_lin: [0.42, 0.47], q_lin: [1.48, 1.52], h_s: [0.42, 0.47, 0.42, 0.47], q_s: [1.48, 1.52]}
    - {h_lin: [0.29, 0.33], q_lin: [1.24, 1.28], h_s: [0.29, 0.33, 0.29, 0.33], q_s: [1.24, 1.28]}
    - {h_lin: [0.86, 0.57], q_lin: [1.04, 2.69], h_s: [0.86, 0.57, 0.85, 0.57], q_s: [1.04, 2.69]}
    - {h_lin: [0.65, 0.66], q_lin: [1.63, 2.0], h_s: [0.65, 0.66, 0.65, 0.66], q_s: [1.62, 2.0]}

x0: [0.032, 0.033, 0.032, 0.033]            # the paper's x0, now around h_ref

disturbance:                                # matched, in input units (m^3/h)
  expr:
    - "0.2*sin(pi/8*cos(3*pi*t) + pi/7*sin(5*pi*t) + 0.04)"
    - "-0.2*cos(pi/8*cos(4*pi*t) + pi/9*cos(3*pi*t) - 0.03)"
  gamma: 0.0
  delta: 0.24                               # the paper's bound (sampled max is 0.2515: see docs)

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
