# Prediction horizon x ISM on/off on the paper example:
#   mmctl sweep configs/four_tank.yaml --sweep-file configs/sweeps/np_ism.yaml --workers 2
#   mmctl plot <sweep folder> --x mpc.Np --metric ise --hue ism.enabled
# Without ISM the MPC sees the nominal multi-model but the plant keeps the matched
# disturbance and the matched part B B+ A of its dynamics: the gap between the two curves is
# what the sliding mode buys.
grid:
  mpc.Np: [2, 4, 6, 8, 10]
  ism.enabled: [true, false]
