"""What every figure of mmctl shares: the size and resolution, Figures made without pyplot,
plain-Unicode labels and tick labels (no mathtext), fixed margins and saving.

matplotlib is imported on the first figure, not with this package: the registry's names
(the files a run may hold, the choices of ``plot --fig``) are read on every run, figures or
not."""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from mmctl._io import atomic_open

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

DPI = 130  # of the saved figures
WIDTH = 8.0  # inches: every figure of a run is this wide
# columns of the min/max envelope: one per pixel of the saved figure's width (an axes is
# narrower, so a column is at most one pixel); a signal with at most RAW_ROWS samples is
# drawn as it is
COLUMNS = int(WIDTH * DPI)
RAW_ROWS = 4 * COLUMNS

# Labels are plain Unicode (subscripts, superscripts, Greek) rather than mathtext: parsing the
# 30 mathtext strings of a run's figures (and building the parser) cost about 0.3 s per run.
_SUBSCRIPT = str.maketrans("0123456789aehklmnopstx", "₀₁₂₃₄₅₆₇₈₉ₐₑₕₖₗₘₙₒₚₛₜₓ")
_SUPERSCRIPT = str.maketrans("0123456789-", "⁰¹²³⁴⁵⁶⁷⁸⁹⁻")


def sub(base: str, index: object) -> str:
    """A label with a Unicode subscript.

    Parameters
    ----------
    base : str
        The symbol, e.g. ``"x"`` or ``"φ"``.
    index : object
        The subscript: digits and the letters a e h k l m n o p s t x are lowered, other
        characters (``,``) stay as they are.

    Returns
    -------
    str
        ``base`` followed by the subscript, e.g. ``sub("u", "0,1") == "u₀,₁"``.
    """
    return base + str(index).translate(_SUBSCRIPT)


def component_label(attrs: dict, which: str, i: int, base: str, index: object = None) -> str:
    """The label of component ``i`` (0-based) of the states (``which = "state"``) or inputs:
    its declared name and unit (``h1 [cm]``: the trace attributes ``state_names``,
    ``state_units``), else ``base`` with the subscript ``index`` (default i + 1)."""
    names = attrs.get(f"{which}_names")
    units = attrs.get(f"{which}_units")
    if names is not None and i < len(names):
        unit = str(units[i]) if units is not None and i < len(units) else ""
        return f"{names[i]} [{unit}]" if unit else str(names[i])
    return sub(base, i + 1 if index is None else index)


def pow10(value: float, pos: int | None = None) -> str:
    """Tick label of a log axis: 10 with a superscript exponent at the powers of ten."""
    if value <= 0 or not np.isfinite(value):
        return ""
    e = np.log10(value)
    if abs(e - round(e)) > 1e-9:
        return f"{value:g}"
    return "10" + str(round(e)).translate(_SUPERSCRIPT)


def symlog_label(value: float, pos: int | None = None) -> str:
    """Tick label of a symlog axis: 0, or a signed :func:`pow10` label."""
    if value == 0:
        return "0"
    text = pow10(abs(value))
    return ("−" + text if value < 0 else text) if text else ""


def y_scale(ax: Axes, scale: str, label: Callable[[float, int | None], str], **kw) -> None:
    """Set the y scale of ``ax`` with ``label`` formatting its major ticks (no minor labels)."""
    from matplotlib.ticker import FuncFormatter, NullFormatter  # lazy: see the module's doc

    ax.set_yscale(scale, **kw)
    ax.yaxis.set_major_formatter(FuncFormatter(label))
    ax.yaxis.set_minor_formatter(NullFormatter())


def log_y(ax: Axes, **kw) -> None:
    """Log scale on y with :func:`pow10` tick labels (no mathtext)."""
    y_scale(ax, "log", pow10, **kw)


def colors() -> list[str]:
    """The colours of matplotlib's property cycle (one per line or group, in order)."""
    from matplotlib import rcParams  # lazy: see the module's doc

    return rcParams["axes.prop_cycle"].by_key()["color"]


def subplots(*args, figsize: tuple[float, float], **kw):
    """A Figure and its axes. Outside IPython the Figure is not registered with pyplot: no
    pyplot import (about 0.2 s) on the way to a saved file, nothing to close. In IPython and
    Jupyter it is pyplot's, so that a notebook shows it at the end of the cell as usual."""
    if "IPython" in sys.modules:
        import matplotlib.pyplot as plt

        return plt.subplots(*args, figsize=figsize, **kw)
    from matplotlib.figure import Figure  # lazy: see the module's doc

    fig = Figure(figsize=figsize)
    return fig, fig.subplots(*args, **kw)


def layout(fig: Figure, left: float = 0.9, right: float = 0.2, top: float = 0.35,
           bottom: float = 0.5, gap: float = 0.25) -> None:
    """Fixed margins and gaps between stacked panels in inches (instead of tight_layout,
    which costs a draw per figure): room for tick labels of up to 6 characters, the y label,
    the title and the x label."""
    w, h = fig.get_size_inches()
    k = len([ax for ax in fig.axes if ax.get_subplotspec() is not None])
    axh = max((h - top - bottom - (k - 1) * gap) / max(k, 1), 0.1)
    fig.subplots_adjust(left=left / w, right=1 - right / w, top=1 - top / h,
                        bottom=bottom / h, hspace=gap / axh)


def release(fig: Figure) -> None:
    """Forget a saved figure (pyplot's, in IPython: else it would be shown and kept)."""
    if "matplotlib.pyplot" in sys.modules:
        sys.modules["matplotlib.pyplot"].close(fig)


def savefig(fig: Figure, p: Path, fmt: str) -> None:
    """Save ``fig`` as ``p`` in format ``fmt`` at :data:`DPI`, atomically
    (:func:`mmctl._io.atomic_open`: a reader finds the old figure or the new one, and a
    symbolic link planted at ``p`` or at a temporary name is never written through).

    Raises
    ------
    mmctl._io.UnsafeFileError
        When ``p`` is a symbolic link.
    OSError
        When the file cannot be written (no temporary is left behind).
    """

    with atomic_open(p, "wb") as fh:
        # fast zlib level for PNG: a quarter of the encoding time, files about 1.5 times larger
        fig.savefig(fh, format=fmt, dpi=DPI,
                    **({"pil_kwargs": {"compress_level": 1}} if fmt == "png" else {}))


def save(fig: Figure, path: str | Path, formats: Sequence[str] = ("png",)) -> list[Path]:
    """Save a figure once per format and release it.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
        The figure (from any function of :mod:`mmctl.plots`).
    path : str or Path
        The file's path without its suffix: ``DIR/compare`` gives ``DIR/compare.png``.
    formats : sequence of str
        ``png``, ``pdf`` or ``svg``, one file each.

    Returns
    -------
    list of Path
        The files written, in the order of ``formats``.
    """
    out = []
    for fmt in formats:
        p = Path(path)
        p = p.with_name(f"{p.name}.{fmt}")
        savefig(fig, p, fmt)
        out.append(p)
    release(fig)
    return out
