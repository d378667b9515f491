# The four-tank example of configs/four_tank_nonlinear.yaml written as a plant of equations
# (plant.kind: equations): the same tank equations S h' = -a sqrt(2 g h) + inflow, the same
# four operating points of Table I, the same pump limits. mmctl linearises f at each point
# (exact Jacobians: the A^alpha of kind four_tank, to rounding) and integrates f itself on the
# fine step. Without the ISM (--set controller.kind=minmax) its trace equals
# four_tank_nonlinear's to 1e-9 relative; with it, within the ISM's chattering band (the two
# formulations round differently and u1 = -beta s/|s| flips at some fine steps):
# tests/plants/test_equations_plant.py. Kind four_tank is a special case of this kind.
name: four_tank_equations
seed: 0

plant:
  kind: equations
  states: [{name: h1, unit: m}, {name: h2, unit: m}, {name: h3, unit: m}, {name: h4, unit: m}]
  inputs:                                   # pump flows, saturated to [lower, upper]
    - {name: qa, unit: m3/h, lower: 0.0, upper: 3.26}
    - {name: qb, unit: m3/h, lower: 0.0, upper: 4.0}
  params: {S: 0.06, a1: 1.31e-4, a2: 1.51e-4, a3: 9.27e-5, a4: 8.82e-5, g: 9.81, ga: 0.3, gb: 0.4}
  f:                                        # dh/dt, m/s; flows in m3/h (1/3600 m3/s)
    - -a1/S*sqrt(2*g*h1) + a3/S*sqrt(2*g*h3) + ga*(1/3600)/S*qa
    - -a2/S*sqrt(2*g*h2) + a4/S*sqrt(2*g*h4) + gb*(1/3600)/S*qb
    - -a3/S*sqrt(2*g*h3) + (1-gb)*(1/3600)/S*qb
    - -a4/S*sqrt(2*g*h4) + (1-ga)*(1/3600)/S*qa
  operating_points:                         # Table I: x = h_s, u = q_s of each row
    - {name: row 1, x: [0.42, 0.47, 0.42, 0.47], u: [1.48, 1.52]}
    - {name: row 2, x: [0.29, 0.33, 0.29, 0.33], u: [1.24, 1.28]}
    - {name: row 3, x: [0.86, 0.57, 0.85, 0.57], u: [1.04, 2.69]}
    - {name: row 4, x: [0.65, 0.66, 0.65, 0.66], u: [1.62, 2.0]}
  equilibrium_tol: 1.0e-3                   # m/s: row 3 is 2.7e-3 off (validate warns)
  simulate: nonlinear
  reference: 4                              # the deviations x, u around row 4
  reference_state: equilibrium              # x_ref: the levels at which u_ref holds the tanks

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
