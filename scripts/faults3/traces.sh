# Issue 20, items 5 (crafted traces; the "Also": corruption inside a trace), 16 (stale runs,
# ensemble times) and 17 (run --from an edited config). Sourced by
# scripts/fault_repros_round3.sh in a fresh temporary folder ($M, $B, $D, $PY and r() given).
# Tests: tests/trace/test_hostile_traces.py, tests/study/test_stale_runs.py, tests/runs/test_run_from.py.
$M run $B $D --out r0 --no-plots >/dev/null 2>&1
craft() {  # craft NAME PYTHON: a copy of r0 as NAME, its traces.h5 changed by PYTHON (f open)
  rm -rf "$1"; cp -r r0 "$1"
  $PY -c "import h5py, numpy as np
f = h5py.File('$1/traces.h5', 'r+')
$2
f.close()"
}
craft c1 'del f["mpc"]; f["mpc"] = np.zeros(3)'
r "20.5 mpc as a dataset: plot F" $M plot c1/traces.h5
craft c2 'n = f["t"].shape[0]; del f["x"]; f.create_dataset("x", data=np.array(["a"] * n, dtype=object), dtype=h5py.string_dtype())'
r "20.5 x as strings: plot F" $M plot c2/traces.h5
craft c3 'x = f["x"][()]; del f["x"]; f["x"] = np.stack([x, x], axis=2)'
r "20.5 3-D x: plot F" $M plot c3/traces.h5
craft c4 'f.attrs["x_lower"] = "bad"'
r "20.5 bad x_lower attribute: plot F" $M plot c4/traces.h5
craft c5 'u = f["u"][:-5]; del f["u"]; f["u"] = u'
r "20.5 rows that do not match: plot F" $M plot c5/traces.h5
craft c6 'del f["x"]; f.create_dataset("x", shape=(10**11, 4), maxshape=(None, 4), dtype="f8", chunks=(8192, 4))'
r "20.5 x declared (1e11, 4) in $(du -h c6/traces.h5 | cut -f1): plot --compare r0 F" $M plot --compare r0 c6/traces.h5 --out cmp
printf 'root:x:0:0:root:/root:/bin/bash\n%.0s' {1..4000} > passwd.txt
craft c7 'n = f["x"].shape[0]; del f["x"]; f.create_dataset("x", shape=(n, 4), dtype="f8", external=[("'"$PWD"'/passwd.txt", 0, n * 32)])'
r "20.5 external storage at a text file: open_trace" $PY -c "import mmctl, sys
try: mmctl.open_trace('c7')
except mmctl.MmctlError as e: sys.exit(f'{type(e).__name__}: {e}')"
head -c 4096 /dev/urandom > noise.bin
craft c8 'n = f["x"].shape[0]; lay = h5py.VirtualLayout(shape=(n, 4), dtype="f8"); lay[:] = h5py.VirtualSource("'"$PWD"'/noise.bin", "x", shape=(n, 4)); del f["x"]; f.create_virtual_dataset("x", lay)'
r "20.5 virtual dataset at a non-HDF5 file: plot F" $M plot c8/traces.h5
craft c9 'del f["x"]; f["x"] = h5py.SoftLink("/x")'
r "20.5 soft-link loop: plot F" $M plot c9/traces.h5
craft c10 'del f["mpc"]'
r "20.5 missing group mpc: plot F" $M plot c10/traces.h5
# the "Also": 4 KB zeroed inside x's stored rows, and NaN written into x (through HDF5)
rm -rf z && cp -r r0 z
off=$($PY -c "import h5py; print(h5py.File('z/traces.h5')['x'].id.get_chunk_info(0).byte_offset + 1024)")
dd if=/dev/zero of=z/traces.h5 bs=1 seek="$off" count=4096 conv=notrunc status=none
r "20.5+ 4 KB zeroed inside x: plot F" $M plot z/traces.h5
mkdir -p sz && $M sweep $B $D -p mpc.Np=5,6 --out sz --no-plots >/dev/null 2>&1
off=$($PY -c "import h5py; print(h5py.File('sz/$(ls sz | grep -m1 Np)/traces.h5')['x'].id.get_chunk_info(0).byte_offset + 1024)")
dd if=/dev/zero of="sz/$(ls sz | grep -m1 Np)/traces.h5" bs=1 seek="$off" count=4096 conv=notrunc status=none
r "20.5+ 4 KB zeroed: sweep --resume (its line about the run)" bash -c "$M sweep $B $D -p mpc.Np=5,6 --out sz --no-plots --resume 2>&1 | grep -m1 Fletcher32 >&2"
craft n1 'f["x"][100, 0] = np.nan'
r "20.5+ NaN written into x of an ok run: verify (as --resume)" $PY -c "import sys; from pathlib import Path; from mmctl.study.resume import verify_run
ok, why = verify_run(Path('n1'), {}); sys.exit(why or 'accepted')"
# item 16: stale runs; ensemble times
mkdir -p st && $M sweep $B $D -p mpc.Np=4,5,6 --out st --no-plots >/dev/null 2>&1
rm "st/$(ls st | grep -m1 Np)/traces.h5"
r "20.16 trace deleted: summarize" $M summarize st
echo '{"status": "ok", "ise": ' > "st/$(ls st | grep Np | sed -n 2p)/summary.json"
r "20.16 summary.json damaged: summarize --stats" bash -c "$M summarize st --stats 2>&1 >/dev/null | grep -m1 summary.json >&2"
echo "   frac_ok of the groups: $(cut -d, -f5 st/stats.csv | sort -u | grep -v frac | tr '\n' ' ')"
mkdir -p en && $M sweep $B $D -p mpc.Np=5,6 --out en --no-plots >/dev/null 2>&1
$PY -c "import h5py; f = h5py.File('en/$(ls en | grep -m1 Np)/traces.h5', 'r+'); f['t'][...] = f['t'][()][::-1].copy()"
r "20.16 t reversed: plot --ensemble" $M plot en --ensemble
# item 17: run --from an edited config.yaml
sed -i 's/^  Np: .*/  Np: 4/' r0/config.yaml
r "20.17 run --from RUN with RUN/config.yaml edited" $M run --from r0 --out r1 --no-plots
