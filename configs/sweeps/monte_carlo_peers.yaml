# The paper's controller against scenario MPC (issue 14) over the Monte Carlo ensemble of
# configs/sweeps/monte_carlo.yaml: 4 controller kinds x 50 seeds = 200 runs of
# configs/four_tank_uncertain.yaml, every kind seeing the same draws for the same seed.
#   mmctl sweep configs/four_tank_uncertain.yaml --sweep-file configs/sweeps/monte_carlo_peers.yaml \
#       --no-plots --workers 2 --out runs/monte_carlo_peers
#   mmctl summarize runs/monte_carlo_peers --stats
#   mmctl plot runs/monte_carlo_peers --ensemble
grid:
  controller.kind: [ism_minmax, ism_multistage, minmax, multistage]
seeds: 50
