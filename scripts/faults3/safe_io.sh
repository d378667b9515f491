# Issue 20, items 2, 3 and 19: planted symbolic links, files of a sweep folder that are not
# small regular files, and summary.csv's cells. Sourced by scripts/fault_repros_round3.sh in a
# fresh temporary folder ($M, $B, $D, $PY and r from _lib.sh).
#
# v ITEM CMD...: as r, and says whether ./victim kept its content ("victim intact").
v() {
  local item="$1"; shift
  printf 'precious\n' > victim
  r "$item" bash -c '"$@" 2>err.txt >/dev/null; rc=$?; s=intact; [ "$(cat victim)" = precious ] || s=OVERWRITTEN
    echo "victim $s; $(grep -v -e "^warning" -e "^\[" err.txt | head -1)" >&2; exit $rc' _ "$@"
}
fresh() { rm -rf W; cp -a SW W; }  # a private copy of the sweep
$M sweep $B $D -p mpc.Np=2,3 --no-plots --out SW >/dev/null 2>&1
RUN=$(ls -d SW/0000-*); RUN=W/${RUN#SW/}

fresh; ln -s "$PWD/victim" W/stats.csv.tmp; ln -s "$PWD/victim" W/stats.md.tmp
v "20.2 links at W/stats.csv.tmp, stats.md.tmp: summarize --stats" $M summarize W --stats
fresh; ln -s "$PWD/victim" W/stats.csv
v "20.2 link at W/stats.csv: summarize --stats" $M summarize W --stats
fresh; ln -s "$PWD/victim" W/summary.csv.tmp; ln -s "$PWD/victim" W/sweep.yaml.tmp
v "20.2 links at summary.csv.tmp, sweep.yaml.tmp: sweep --resume" $M sweep $B $D -p mpc.Np=2,3 --no-plots --out W --resume
fresh; cp W/sweep.yaml victim.yaml; rm W/sweep.yaml; ln -s "$PWD/victim.yaml" W/sweep.yaml
r "20.2 link at W/sweep.yaml: sweep --resume" $M sweep $B $D -p mpc.Np=2,3 --no-plots --out W --resume
fresh; ln -s "$PWD/victim" W/ensemble.png
v "20.2 link at W/ensemble.png: plot --ensemble" $M plot W --ensemble
fresh; ln -s "$PWD/victim" "$RUN/fig1.png"
v "20.2 link at RUN/fig1.png: plot RUN" $M plot "$RUN" --fig 1
fresh; $PY -c "import csv,sys; p='W/summary.csv'; rows=list(csv.DictReader(open(p))); rows[0]['dir']='$PWD/SW/'+rows[0]['dir']; w=csv.DictWriter(open(p,'w',newline=''),list(rows[0])); w.writeheader(); w.writerows(rows)"
r "20.2 summary.csv dir absolute (out of W): plot --ensemble" $M plot W --ensemble
fresh; rm W/.locks/sweep.lock; ln -s "$PWD/made-by-link" W/.locks/sweep.lock
r "20.2 dangling link at .locks/sweep.lock: sweep --resume" bash -c "$M sweep $B $D -p mpc.Np=2,3 --no-plots --out W --resume; rc=\$?; [ -e made-by-link ] && echo 'made-by-link CREATED' >&2; exit \$rc"

fresh; rm W/sweep.yaml; mkfifo W/sweep.yaml
r "20.3 fifo sweep.yaml: sweep --resume" timeout 60 $M sweep $B $D -p mpc.Np=2,3 --no-plots --out W --resume
fresh; rm W/sweep.yaml; ln -s /dev/zero W/sweep.yaml
r "20.3 sweep.yaml -> /dev/zero: sweep --resume" timeout 60 $M sweep $B $D -p mpc.Np=2,3 --no-plots --out W --resume
fresh; rm "$RUN/summary.json"; mkfifo "$RUN/summary.json"
r "20.3 fifo RUN/summary.json: sweep --resume (damaged, rerun)" bash -c "timeout 120 $M sweep $B $D -p mpc.Np=2,3 --no-plots --out W --resume 2>&1 >/dev/null | grep -m1 note >&2; exit \${PIPESTATUS[0]}"
fresh; rm "$RUN/summary.json"; ln -s /dev/zero "$RUN/summary.json"
r "20.3 RUN/summary.json -> /dev/zero: sweep --resume (damaged, rerun)" bash -c "timeout 120 $M sweep $B $D -p mpc.Np=2,3 --no-plots --out W --resume 2>&1 >/dev/null | grep -m1 note >&2; exit \${PIPESTATUS[0]}"
fresh; rm W/summary.csv; truncate -s 2G W/summary.csv
r "20.3 2 GB sparse summary.csv: summarize" timeout 60 $M summarize W
fresh; rm W/summary.csv; mkfifo W/summary.csv
r "20.3 fifo summary.csv: plot --ensemble" timeout 60 $M plot W --ensemble
rm -rf W

r "20.19 sweep -p name==1+1,plain: summary.csv header, cells" bash -c "$M sweep $B $D -p 'name==1+1,plain' --no-plots --out SN >/dev/null 2>&1; cut -d, -f2,4 SN/summary.csv | tr '\n' ' ' >&2"
