# Issue 20, items 1, 4, 8, 9, 18 (closed pipes, bounded waits, figures after a kill, early
# SIGTERM). Sourced by scripts/fault_repros_round3.sh in a fresh folder: $M $B $D $PY and r().
statuses() { cut -d, -f5 "$1/summary.csv" | tail -n +2 | tr '\n' ' '; }

r "20.1 sweep 2>&1 | head -1" bash -c "$M sweep $B $D -p mpc.Np=2,3,4 --no-plots --out bp 2>&1 | head -1 >/dev/null; exit \${PIPESTATUS[0]}"
echo "     summary.csv: $(statuses bp)(expected: ok ok ok)"
r "20.1 compare 2>&1 | head -1" bash -c "$M compare $B $D --controllers ism_minmax,minmax,nominal --out c 2>&1 | head -1 >/dev/null; exit \${PIPESTATUS[0]}"
echo "     compare: $(ls c/compare.csv c/compare.md 2>&1 | tr '\n' ' ')summary.csv: $(statuses c)"
r "20.1 sweep 2>/dev/full" bash -c "$M sweep $B $D -p mpc.Np=2,3 --no-plots --out full 2>/dev/full"
echo "     summary.csv: $(statuses full)(expected: ok ok)"

$M sweep $B -p simulation.duration=300,60 --no-plots --out hb --worker-timeout 3 >/dev/null 2>hb.err & SP=$!
timeout 60 bash -c 'until ls hb/.logs/worker-*.log hb/0000*/traces.h5.partial >/dev/null 2>&1; do sleep 0.05; done'
W=$(ls hb/.logs | sed 's/worker-//;s/\.log//' | head -1); kill -STOP "$W"
wait $SP; echo "20.4 kill -STOP a sweep worker | exit $? | $(grep -m1 'timed out' hb.err)"
echo "     summary.csv: $(statuses hb | cut -c1-60)... (the stopped run failed, the other ok)"

$M run $B --set simulation.duration=200 --out k8 >/dev/null 2>&1 & RP=$!
timeout 120 bash -c 'until [ -e k8/fig1.png ]; do sleep 0.02; done'; kill -KILL $RP; wait $RP 2>/dev/null
DEAD=$($PY -c 'import subprocess, sys; p = subprocess.Popen([sys.executable, "-c", "pass"]); p.wait(); print(p.pid)')
mkdir -p "k8/.figures.partial-$DEAD"
echo "     after SIGKILL during the figures: plot_error $(grep -c plot_error k8/summary.json), $(ls k8 | grep -c png) png"
r "20.8 plot RUN (a dead .figures.partial)" $M plot k8
echo "     $(ls -a k8 | grep -c figures.partial) partial folders left, plot_error $(grep -c plot_error k8/summary.json)"
mkdir -p "k8/.figures.partial-$DEAD"
r "20.8 run --overwrite (with it)" $M run $B $D --out k8 --overwrite --no-plots

$M sweep $B $D -p mpc.Np=2,3 --out f9 >/dev/null 2>&1
R9=$(ls -d f9/0000*); rm "$R9/fig3.png" "$R9/fig4.png"
$PY -c "import json, sys; p = sys.argv[1] + '/summary.json'; s = json.load(open(p)); s['plot_error'] = 'figures not drawn'; json.dump(s, open(p, 'w'))" "$R9"
echo "20.9 sweep --resume (a run killed in its figures) | $($M sweep $B $D -p mpc.Np=2,3 --out f9 --resume 2>/dev/null | head -1)"
echo "     $R9: $(ls $R9 | grep -c png) png, plot_error $(grep -c plot_error $R9/summary.json)"

$M run $B $D --no-plots --out t18 >/dev/null 2>t18.err & TP=$!
timeout 30 bash -c "until [ \$(( 0x\$(awk '/^SigCgt/{print \$2}' /proc/$TP/status) & 0x4000 )) -ne 0 ]; do sleep 0.01; done"
kill -TERM $TP; wait $TP; echo "20.18 SIGTERM at once (run) | exit $? | $(tail -1 t18.err)"
$M sweep $B $D -p "simulation.duration=linspace(10,60,3000)" --no-plots --out s18 >/dev/null 2>s18.err & TP=$!
timeout 60 bash -c "until grep -q yaml/_yaml /proc/$TP/maps 2>/dev/null; do sleep 0.01; done"
kill -TERM $TP; wait $TP; echo "20.18 SIGTERM in a sweep's build phase | exit $? | $(tail -1 s18.err)"
