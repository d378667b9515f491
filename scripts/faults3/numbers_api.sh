# Issue 20, items 6, 7, 10, 12, 13, 14, 15: numbers (non-finite phi), sweep draws, the Python
# API's error contract, messages. Sourced by scripts/fault_repros_round3.sh in a fresh temp dir.
info=$($M info $B --set 'disturbance.expr=["log(x1)","0"]' 2>&1); code=$?
echo "20.6 info log(x1) | exit $code | $(echo "$info" | grep -c '\[disturbance-nonfinite\]') disturbance-nonfinite finding(s), $(echo "$info" | grep -c Traceback) traceback(s)"
echo "20.6 validate log(t-1) | $($M validate $B --set 'disturbance.expr=["log(t-1)","0"]' 2>&1 | grep -c 'disturbance-nonfinite') disturbance-nonfinite finding(s)"
$M run $B $D --set 'disturbance.expr=["log(t-1)","0"]' --out rn --no-plots >/dev/null 2>&1
echo "20.7 run log(t-1) | summary.json: $($PY -c 'import json;d=json.load(open("rn/summary.json"));u=d["uncertainty"];print("status_reasons", d["status_reasons"], "a2_holds", u["a2_holds"], "max_norm_phi", u["max_norm_phi"])')"
$M run $B $D --set seed=1 --set disturbance.delta=0.24 --set 'disturbance.noise={kind: white, std: 1.0e+308, clip_to_delta: true}' --out nz --no-plots >/dev/null 2>&1
echo "20.7 noise std 1e308 clip | summary.json: $($PY -c 'import json;d=json.load(open("nz/summary.json"));u=d["uncertainty"];print("status_reasons", d["status_reasons"], "a2_holds", u["a2_holds"])')"
echo "20.14 overflowing phi | RuntimeWarning lines: $($M run $B $D --set 'disturbance.expr=["1e300*x1*x1*x1","0"]' --out ov --no-plots 2>&1 | grep -c RuntimeWarning)"
printf 'random: {samples: 3, seed: 1, params: {simulation.record_every: {randint: [1, 99999999999999999999999]}}}\n' > big.yaml
r "20.10 randint beyond int64" $M sweep $B $D --sweep-file big.yaml --dry-run
printf 'random: {samples: 6, seed: 1, params: {mpc.Np: {choice: [2, 3]}}}\n' > rep.yaml
r "20.13 repeated choice draws (accepted, deduplicated)" $M sweep $B $D --sweep-file rep.yaml --dry-run
printf 'grid: {mpc.Np: [4, 4]}\n' > dup.yaml
r "20.13 identical grid points (names --sweep-file, not -p)" $M sweep $B $D --sweep-file dup.yaml --dry-run
echo "20.12 API: workers=0, executor=bogus, samples x, params 4 and [], by=123, deep dict | $($PY -c '
import sys, tempfile, mmctl
B = sys.argv[1]; out = tempfile.mkdtemp() + "/s"; root = cur = {}
for _ in range(10000): cur["a"] = {}; cur = cur["a"]
calls = [lambda: mmctl.sweep(B, {"mpc.Np": [2]}, out, workers=0), lambda: mmctl.sweep(B, {"mpc.Np": [2]}, out, executor="bogus"),
         lambda: mmctl.sweep(B, None, out, random={"samples": "x"}), lambda: mmctl.sweep(B, {"mpc.Np": 4}, out),
         lambda: mmctl.sweep(B, {"mpc.Np": []}, out), lambda: mmctl.stats(out, by=123), lambda: mmctl.load_config({"extra": root})]
ok = 0
for f in calls:
    try: f()
    except mmctl.MmctlError: ok += 1
    except BaseException: pass
print(f"{ok} of {len(calls)} calls raise MmctlError")
' $B 2>&1)"
r "20.15 --out /proc/x" $M run $B $D --out /proc/x --no-plots
ln -s "$PWD/nowhere/dir" dangling
r "20.15 dangling-symlink --out" $M run $B $D --out dangling --no-plots
r "20.15 300-character --out" $M run $B $D --out "$(printf 'a%.0s' $(seq 300))" --no-plots
r "20.15 t**64.0000001" $M validate $B --set 'disturbance.expr=["t**64.0000001","0"]'
r "20.15 flat 42-term sum" $M validate $B --set "disturbance.expr=[\"$(printf 't+%.0s' $(seq 41))t\",\"0\"]"
