# Issue 20, item 11: resource bounds (sourced by scripts/fault_repros_round3.sh in a temp dir).
# 11a: 100,000 seeds validated once (was > 300 s silent); the last line counts the runs
r "20.11a seeds 100000 --dry-run (runs listed)" bash -c "timeout 120 $M sweep $B $D --seeds 100000 --dry-run | tail -1 >&2"
# 11b: summarize of 100,000 rows (was > 280 s, 1.47 GB): time and peak memory
$PY - <<'PY'
import csv
hdr = ["run_id", "name", "dir", "seed", "status", "ise", "max_abs_s", "warnings", "why"]
with open("summary.csv", "w", newline="") as fh:
    w = csv.writer(fh); w.writerow(hdr)
    for i in range(100_000):
        w.writerow([f"{i:012x}", f"seed={i}", f"{i:05d}-seed={i}", i, "ok", 1 / (i + 1), i * 1e-9, "", ""])
PY
r "20.11b summarize 100k rows (time, peak KB)" bash -c "/usr/bin/time -f '%e s, %M KB' timeout 120 $M summarize . >/dev/null"
# 11c: n = m = 50, N = 4, Np = 100 (at MAX_PREDICTION_ROWS): refused before any design
$PY - <<'PY'
import json
n, N = 50, 4
eye = [[float(i == j) for j in range(n)] for i in range(n)]
A = [[[-1.0 if i == j else 0.0 for j in range(n)] for i in range(n)] for _ in range(N)]
json.dump({"name": "big", "plant": {"kind": "linear", "A": A, "B": eye}, "x0": [0.1] * n,
           "ism": {"enabled": True, "gain": 3.0, "offset": 0.3, "beta_max": 0.5},
           "mpc": {"Np": 100, "Ts": 0.1, "Q": 1.0, "R": 0.1, "x_bounds": {"lower": -1, "upper": 1},
                   "u_bounds": {"lower": -3, "upper": 3}},
           "simulation": {"duration": 0.2, "step": 0.01, "record_every": 1}}, open("big.yaml", "w"))
PY
r "20.11c validate n=m=50 N=4 Np=100" timeout 60 $M validate big.yaml
r "20.11c run n=m=50 N=4 Np=100" timeout 60 $M run big.yaml --out big --no-plots
# 11d: mmctl.simulate of a trace larger than memory and the 20 GB cap (was a MemoryError)
r "20.11d mmctl.simulate 146 GB trace" timeout 60 $PY -c "
import mmctl, sys
try:
    mmctl.simulate(mmctl.load_config('$B', {'simulation.duration': 1.2e6, 'simulation.record_every': 1}))
except mmctl.MmctlError as e:
    sys.exit(print(f'{type(e).__name__}: {e}', file=sys.stderr) or 2)"
# 11e: --workers 40 (was 40 processes, 4.3 GB)
r "20.11e sweep --workers 40" timeout 60 $M sweep $B $D -p mpc.Np=2,3 --workers 40 --no-plots --out w40
r "20.11e mmctl.sweep(workers=40)" timeout 60 $PY -c "
import mmctl, sys
try:
    mmctl.sweep('$B', {'mpc.Np': [2, 3]}, 'w40api', workers=40)
except mmctl.MmctlError as e:
    sys.exit(print(f'{type(e).__name__}: {e}', file=sys.stderr) or 2)"
