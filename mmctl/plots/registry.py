"""The registry of a run's figures: name -> :class:`FigureSpec`.

``mmctl run`` and ``mmctl plot`` draw every figure of :data:`FIGURES` that applies to the trace,
``plot --fig`` offers their names, and ``run --overwrite`` accepts a folder that holds their
files. Adding a figure is one function (of a :class:`~mmctl.trace.Trace`, returning a
Figure) and one line here."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from mmctl.plots._common import save
from mmctl.plots.paper import fig1, fig2, fig3, fig4, fig5

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.figure import Figure

    from mmctl.trace import Trace

FORMATS = ("png", "pdf", "svg")  # the formats a figure is saved in (plot --format)


@dataclass(frozen=True)
class FigureSpec:
    """One figure of a run.

    Parameters
    ----------
    name : str
        Its name and the stem of its files (``fig1`` -> ``fig1.png``); ``plot --fig`` takes it,
        or its number for a name ``fig<k>``.
    draw : callable
        Trace -> matplotlib Figure (nothing saved).
    title : str
        What it shows, in a few words (messages).
    requires : tuple of str
        The trace's signals it draws beyond those every trace has (``h`` and ``q`` of the
        nonlinear plant): it applies only to a trace that records them.
    plants : str
        The plants whose traces record ``requires`` (messages).
    """

    name: str
    draw: Callable[[Trace], Figure]
    title: str
    requires: tuple[str, ...] = ()
    plants: str = "every plant"

    def applies(self, trace: Trace) -> bool:
        """Whether ``trace`` records the signals this figure draws."""
        return all(k in trace.data for k in self.requires)


FIGURES: dict[str, FigureSpec] = {spec.name: spec for spec in (
    FigureSpec("fig1", fig1, "Fig. 1, state and disturbance"),
    FigureSpec("fig2", fig2, "Fig. 2, MPC input and sliding variable"),
    FigureSpec("fig3", fig3, "Fig. 3, min-max cost"),
    FigureSpec("fig4", fig4, "Fig. 4, optimal weights and active model"),
    FigureSpec("fig5", fig5, "Fig. 5, levels and flows", ("h", "q"), "the nonlinear plant"),
)}


def figure_name(key: int | str) -> str:
    """The registry name of ``key``: a name of :data:`FIGURES`, or ``k`` for ``fig<k>``.

    Raises
    ------
    KeyError
        When ``key`` names no registered figure.
    """
    name = f"fig{key}" if isinstance(key, int) or str(key).isdigit() else str(key)
    if name not in FIGURES:
        raise KeyError(key)
    return name


def figure_choices() -> list[str]:
    """What ``plot --fig`` offers, one per registered figure: ``k`` for a name ``fig<k>``, else
    the name (:func:`figure_name` takes both)."""
    return [n[3:] if n.startswith("fig") and n[3:].isdigit() else n for n in FIGURES]


def figure_list(names: Iterable[str]) -> str:
    """Figure names for a message, ``fig<k>`` as ``k``: ``1-4`` for fig1..fig4 (three or more
    consecutive numbers), else joined by commas."""
    short = [n[3:] if n.startswith("fig") and n[3:].isdigit() else n for n in names]
    if len(short) > 2 and all(s.isdigit() for s in short) and \
            [int(s) for s in short] == list(range(int(short[0]), int(short[0]) + len(short))):
        return f"{short[0]}-{short[-1]}"
    return ", ".join(short)


def figure_files(formats: Sequence[str] = FORMATS) -> set[str]:
    """The file names of every registered figure in every format (what a run folder may hold)."""
    return {f"{name}.{fmt}" for name in FIGURES for fmt in formats}


def save_figures(trace: Trace, out: str | Path, figures: Iterable[int | str] | None = None,
                 formats: Sequence[str] = ("png",)) -> list[Path]:
    """Draw the figures of a trace and save them as a run does.

    Parameters
    ----------
    trace : Trace
        The run's trace (lazy or in memory).
    out : str or Path
        The folder (made when missing); a figure is saved as ``out/<name>.<fmt>``.
    figures : iterable of int or str, optional
        Names of :data:`FIGURES` (or ``k`` for ``fig<k>``); default every registered one.
        A figure that does not apply to the trace (:meth:`FigureSpec.applies`) is skipped.
    formats : sequence of str
        ``png``, ``pdf``, ``svg``: one file per figure and format.

    Returns
    -------
    list of Path
        The files written, figure by figure, in the order of ``figures``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name in (list(FIGURES) if figures is None else [figure_name(k) for k in figures]):
        spec = FIGURES[name]
        if not spec.applies(trace):
            continue
        written += save(spec.draw(trace), out / name, formats)
    return written
