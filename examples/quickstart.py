"""The paper example from Python in five lines: load, simulate in memory, read the summary,
draw Fig. 1-4, open the signals in xarray/pandas (needs `pip install "mmctl[analysis]"`).

    python examples/quickstart.py [OUT_DIR]
"""

import sys
from pathlib import Path

import mmctl

ROOT = Path(__file__).resolve().parents[1]
out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path("quickstart-figures")

cfg = mmctl.load_config(ROOT / "configs" / "four_tank.yaml", {"simulation.duration": 300.0})
res = mmctl.simulate(cfg)  # in memory: nothing is written
print(f"status {res.status}, ISE {res.summary['ise']:.4f}, "
      f"final |x| {res.summary['final_norm_x']:.2e}, {res.summary['samples']} samples")

out.mkdir(parents=True, exist_ok=True)
for k, fig in enumerate((mmctl.plots.fig1, mmctl.plots.fig2, mmctl.plots.fig3,
                         mmctl.plots.fig4), start=1):
    fig(res.trace).savefig(out / f"fig{k}.png", dpi=80)

ds = res.trace.to_xarray()  # dims t, state, input, model, sample...; units as attributes
print(ds["x"].attrs.get("units"), ds["x"].sizes)
frame = res.trace.samples_frame()  # one row per MPC sample
print(frame[["t", "status"]].tail(3).to_string(index=False))
