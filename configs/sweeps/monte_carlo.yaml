# The Monte Carlo study of the paper example under uncertainty (issue 13): 100 seeds x ISM on/off
# = 200 runs of configs/four_tank_uncertain.yaml. Each seed draws its own switching signal
# (dwell times uniform in 50-300 s), its own band-limited noise (added to the paper's matched
# disturbance, the sum clipped to ||phi|| <= delta of Assumption A2) and its own 5 % mismatch
# of the simulated models; ISM on and off see the same draws for the same seed.
#   mmctl sweep configs/four_tank_uncertain.yaml --sweep-file configs/sweeps/monte_carlo.yaml \
#       --no-plots --workers 2 --out runs/monte_carlo
#   mmctl summarize runs/monte_carlo --stats        # stats.csv, stats.md (per ISM on / off)
#   mmctl plot runs/monte_carlo --ensemble          # ensemble.png: median and 5-95 % bands
# Without ISM the MPC still predicts with the sliding dynamics (as in np_ism.yaml): the gap
# between the two groups is what the sliding mode buys against this uncertainty.
grid:
  ism.enabled: [true, false]
seeds: 100
