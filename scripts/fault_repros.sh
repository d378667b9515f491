#!/usr/bin/env bash
# The fault reproductions of issue 12 ("Faults and hostile input, round two"), run against this
# checkout: one line each, "item | exit code | first line of stderr". Needs root for the tmpfs
# of item 2 (skipped otherwise) and takes about a minute. Each item is also a test in
# tests/runs/, tests/study/, tests/cli/test_exit_codes.py or tests/config/test_fuzz.py; this script is for
# looking at the messages as a user meets them.
#   bash scripts/fault_repros.sh
set -u
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
M="${MMCTL:-$ROOT/.venv/bin/mmctl}"
B="$ROOT/configs/four_tank.yaml"
D="--set simulation.duration=60"
WORK="$(mktemp -d)"
trap 'mountpoint -q "$WORK/t" && umount "$WORK/t"; rm -rf "$WORK"' EXIT
cd "$WORK"
r() { local item="$1"; shift; local out err code; err=$( "$@" 2>&1 >/dev/null ); code=$?; echo "$item | exit $code | $(echo "$err" | grep -v '^warning' | head -1)"; }
$M run $B $D --out good --no-plots >/dev/null 2>&1
sum_before=$(cat good/summary.json | md5sum)
r "1 overwrite+bad seed" $M run $B $D --out good --overwrite --set seed=18446744073709551616
echo "   previous run intact: $([ "$(cat good/summary.json | md5sum)" = "$sum_before" ] && echo yes || echo NO)"
mkdir -p t
if mount -t tmpfs -o size=2m tmpfs t 2>/dev/null; then
  r "2 full disk" $M run $B $D --set simulation.record_every=1 --out t/r --force
  echo "   partial status: $("$(dirname "$M")/python" -c "import h5py;f=h5py.File('t/r/traces.h5.partial');print(f.attrs['status'])" 2>&1)"
  umount t
else
  echo "2 full disk | skipped (mounting a tmpfs needs root)"
fi
r "7a 2e9 fine steps, every one recorded" $M run $B --set simulation.step=1e-6 --set simulation.duration=2000 --set simulation.record_every=1 --out x7a
r "7b Np=1000" $M run $B --set mpc.Np=1000 --out x7b
r "7c huge grid dry-run" $M sweep $B -p 'seed=range(100000)' -p 'mpc.Np=range(1,1000)' --dry-run
r "8a /dev/zero" $M run /dev/zero
mkfifo fifo; r "8b FIFO" timeout 20 $M run fifo
python3 -c "print('name: x\nseed: ' + '9'*5000)" > big.yaml
r "10 huge int" $M validate big.yaml
r "10b huge int --set" $M validate $B --set seed=$(python3 -c "print('9'*5000)")
r "11 seed 2^64 validate" $M validate $B --set seed=18446744073709551616
r "11b seed -2^63-1 run" $M run $B $D --set seed=-9223372036854775809 --out x11
$M sweep $B $D -p mpc.Np=2,3 --out sw --no-plots >/dev/null 2>&1
cp sw/sweep.yaml sw.bak; echo "- 1" > sw/sweep.yaml
r "12a corrupt sweep.yaml resume" $M sweep $B $D -p mpc.Np=2,3 --out sw --resume --no-plots
cp sw.bak sw/sweep.yaml; d=$(ls -d sw/*/ | head -1); echo "[1, 2]" > $d/summary.json
r "12b corrupt summary.json resume (rerun)" $M sweep $B $D -p mpc.Np=2,3 --out sw --resume --no-plots
printf 'run_id,name,status\nabc,x\n' > sw/summary.csv
r "12c short csv row summarize" $M summarize sw
mkdir -p ro && chmod 555 ro
if [ "$(id -u)" -ne 0 ]; then
  r "14a permission at mkdir" $M run $B $D --out "$WORK/ro/x" --no-plots
else
  echo "14a permission at mkdir | skipped as root (root writes anywhere; see tests/cli/test_exit_codes.py)"
fi
ln -sfn good link
r "14b overwrite symlink" $M run $B $D --out link --overwrite
echo garbage > bad.h5
r "14c unreadable trace" $M plot bad.h5
r "14d Ts=1e300" $M run $B --set mpc.Ts=1e300 --set simulation.step=1e299 --set simulation.duration=1e301 --out x14d
printf 'a: &a {name: x}\nb:\n  <<: *a\n' > merge.yaml
r "14e merge key" $M validate merge.yaml
r "16a info | head -1" bash -c "$M info $B | head -1 >/dev/null; exit \${PIPESTATUS[0]}"
r "16b sweep --dry-run | head -1" bash -c "$M sweep $B -p mpc.Np=2,3,4 --dry-run | head -1 >/dev/null; exit \${PIPESTATUS[0]}"
r "17 unreachable scheduler" $M sweep $B $D -p mpc.Np=2 --executor dask --scheduler tcp://127.0.0.1:1 --out dsk --no-plots
echo "   leftover after 17: $(ls dsk 2>/dev/null | tr '\n' ' ')"
r "17b retry with a local pool" $M sweep $B $D -p mpc.Np=2 --out dsk --no-plots
