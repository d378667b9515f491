"""Resuming a sweep: which runs of a sweep folder are complete, and whether each one really is
this sweep's run.

``--resume`` skips a run only when :func:`verify_run` accepts its folder (summary.json,
traces.h5 read through, the resolved config is this run's); anything else is damaged and
rerun. A sweep folder is resumed by the same sweep (the same fingerprint) or by one that only
grows it (:func:`resumed_spec`).
"""

from __future__ import annotations

import contextlib
import math
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from mmctl._io import UnsafeFileError, read_bytes
from mmctl.config import get_path, parse_yaml, read_text_file
from mmctl.config.files import MAX_FILE_BYTES
from mmctl.errors import MmctlError, RunError, one_line
from mmctl.runs.directory import read_summary as summary_and_why
from mmctl.runs.directory import run_is_complete
from mmctl.runs.metrics import RUN_METRICS
from mmctl.status import FINISHED
from mmctl.study.grammar import MAX_RUNS, format_value
from mmctl.study.spec import RunSpec, SweepChangedError, SweepSpec, config_hash, grow


def run_state(run_dir: Path) -> tuple[str, dict | None]:
    """The state of a run folder, by a quick look (:func:`verify_run` is the check of a run that
    ``--resume`` would skip).

    Parameters
    ----------
    run_dir
        The run's folder.

    Returns
    -------
    tuple of (str, dict or None)
        ``complete`` (finished ok, degraded or diverged, its trace committed), ``failed``,
        ``incomplete`` or ``missing``, and the summary.json read to decide it.
    """
    if not run_dir.exists():
        return "missing", None
    s = read_summary(run_dir)
    if s is not None and run_is_complete(run_dir):
        return "complete", s
    if s is not None and s.get("status") == "failed":
        return "failed", s
    return "incomplete", s


def read_summary(run_dir: Path) -> dict | None:
    """The run's summary.json, or None when it is missing, not a small regular file
    (:func:`mmctl.runs.directory.read_summary`), does not parse or is not a mapping."""
    return summary_and_why(run_dir)[0]


# what every summary.json of a finished (or diverged) run holds, and their JSON types
REQUIRED = {"status": str, "samples": int, "status_counts": dict, "fine_steps": int,
            "warnings": list, **{m.name: (int, float, type(None)) for m in RUN_METRICS}}
# sweep.yaml larger than this is not read: a config's cap (the base, the grid) and 1 KB per
# run of the largest sweep (grammar.MAX_RUNS runs; a run's entry is ~130 bytes with one key)
MAX_SWEEP_BYTES = MAX_FILE_BYTES + MAX_RUNS * 1024
TRACE_READ_ROWS = 65536  # rows per read when a trace is checked (memory stays bounded)


def summary_problem(summary: dict | None) -> str:
    """Why a run's summary.json (as :func:`read_summary` read it) is not that of a finished
    run ("" when it is): missing or not a mapping, a status other than ``ok``, ``degraded``
    or ``diverged``, a :data:`REQUIRED` field missing, of another type or not finite."""
    if summary is None:
        return "summary.json is missing, unreadable or not a mapping"
    if summary.get("status") not in FINISHED:
        return f"summary.json status is {summary.get('status')!r}"
    for key, types in REQUIRED.items():
        v = summary.get(key)
        if key not in summary or isinstance(v, bool) or not isinstance(v, types):
            return f"summary.json lacks a valid {key!r}"
        if isinstance(v, float) and not math.isfinite(v):
            return f"summary.json has a non-finite {key!r}"
    return ""


def verify_run(run_dir: Path, expected_overrides: dict[str, Any],
               run_id: str | None = None) -> tuple[bool, str]:
    """Whether a run folder holds the complete result of this run of the sweep: (ok, why not).

    * summary.json parses, is a mapping, its status is ``ok``, ``degraded`` or ``diverged``
      and it holds the required fields (:data:`REQUIRED`) with their types;
    * traces.h5 opens, its root attribute ``complete`` is true and every dataset reads;
    * the resolved config in the trace (attribute ``config``) equals the run's config.yaml;
    * that config is this run of the sweep: each override has the sweep's value and (with
      ``run_id``) its hash is the run's id (the hash of base + overrides, resolved).

    Parameters
    ----------
    run_dir
        The run's folder.
    expected_overrides
        The run's swept values (dotted key -> value).
    run_id
        The run's id (:func:`mmctl.study.spec.config_hash` of its resolved config), or None.

    Returns
    -------
    tuple of (bool, str)
        Whether the folder holds this run, complete, and why not ("" when it does).
    """
    summary = read_summary(run_dir)
    why = summary_problem(summary)
    if why:
        return False, why
    trace = run_dir / "traces.h5"
    if not trace.is_file():
        return False, "no traces.h5"
    try:
        trace_config = _check_trace(trace)
    except MmctlError as exc:  # the format's checks and every read: one line
        return False, f"traces.h5 {str(exc).removeprefix(str(trace)).strip()}"[:240]
    except Exception as exc:  # h5py raises OSError, KeyError, RuntimeError, ValueError, ...
        return False, f"traces.h5 does not read ({one_line(exc)[:120]})"
    if isinstance(trace_config, str) and trace_config.startswith("!"):
        return False, trace_config[1:]
    try:
        on_disk = yaml.safe_load(read_text_file(run_dir / "config.yaml", "config.yaml"))
        in_trace = yaml.safe_load(trace_config)
    except (MmctlError, ValueError, yaml.YAMLError) as exc:
        return False, f"config.yaml or the trace's config does not read ({one_line(exc)[:120]})"
    if not isinstance(on_disk, dict) or on_disk != in_trace:
        return False, "the trace's config differs from config.yaml"
    for key, value in expected_overrides.items():
        found, got = get_path(on_disk, key)
        if not found or not _same(got, value):
            return False, f"config.yaml has {key} = {format_value(got) if found else 'nothing'}, " \
                f"the sweep {format_value(value)}"
    if run_id is not None:
        if config_hash(on_disk) != run_id:
            return False, "config.yaml is not this run's resolved config (another config hash)"
    return True, ""


def _check_trace(path: Path) -> str:
    """Open a trace through the format's checks (:func:`mmctl.trace.guard.open_checked`: a
    regular file, hard links, storage in the file, declared sizes, the schema), check
    ``complete``, read every dataset in slices (each chunk's Fletcher32 checksum is verified
    as it is read: bytes altered on disk fail here) and check that ``t`` and ``x`` are finite
    (the simulator records only finite states: a diverged run stops before); its config (or
    ``"!why"``).

    Raises
    ------
    TraceError
        When it does not open, does not fit the format or a read fails.
    """
    import h5py  # heavy: loaded only when a trace is verified (summarize reads no trace)

    from mmctl.trace.guard import open_checked

    with open_checked(path) as (f, _):
        if not bool(f.attrs.get("complete", False)):
            return "!traces.h5 is not marked complete"
        config = f.attrs.get("config")
        if isinstance(config, bytes):
            config = config.decode("utf-8")
        if not isinstance(config, str):
            return "!traces.h5 holds no config"
        datasets: list = []
        f.visititems(lambda name, obj: datasets.append(obj) if isinstance(obj, h5py.Dataset) else None)
        for ds in datasets:
            if ds.shape == ():
                ds[()]
                continue
            finite = ds.name in ("/t", "/x")
            for i in range(0, ds.shape[0], TRACE_READ_ROWS):
                block = ds[i:i + TRACE_READ_ROWS]
                if finite and not np.isfinite(block).all():
                    row = i + int(np.flatnonzero(~np.isfinite(block).reshape(len(block), -1)
                                                 .all(axis=1))[0])
                    return (f"!traces.h5 has a non-finite {ds.name[1:]} at row {row} (mmctl "
                            "records only finite times and states): the trace was altered")
        return config


def _same(a: Any, b: Any) -> bool:
    """Equal as resolved values (1 == 1.0, lists and mappings element by element)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b or (isinstance(a, bool) and isinstance(b, bool) and a == b)
    return a == b


def read_sweep_yaml(path: Path) -> dict:
    """A sweep folder's sweep.yaml as a mapping.

    Parameters
    ----------
    path
        The sweep.yaml.

    Returns
    -------
    dict
        Its mapping (with a string ``fingerprint``).

    Raises
    ------
    RunError
        Naming the file when it does not read, does not parse or is not such a mapping.
    """
    try:
        text = read_bytes(path, MAX_SWEEP_BYTES).decode("utf-8")
    except UnsafeFileError as exc:
        raise RunError(f"{path} is not a readable sweep file ({exc.reason}; expected a regular "
                       f"file of at most {MAX_SWEEP_BYTES // 2**20} MB): restore it or choose "
                       "another --out") from None
    except UnicodeDecodeError as exc:
        raise RunError(f"{path} is not a readable sweep file ({one_line(exc)}): restore it or "
                       "choose another --out") from None
    try:
        doc = parse_yaml(text, str(path), str(path), mapping=False)
    except MmctlError as exc:
        raise RunError(f"{path} is corrupt ({exc}): restore it or choose another --out") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("fingerprint"), str):
        raise RunError(f"{path} is corrupt (expected a mapping with a fingerprint, got "
                       f"{type(doc).__name__}): restore it or choose another --out")
    return doc


def needs_run(r: RunSpec, out: Path, retry_failed: bool) -> tuple[bool, str, dict | None]:
    """Whether run ``r`` of a sweep in ``out`` must (re)run. Every run that would be skipped is
    verified (:func:`verify_run`).

    Parameters
    ----------
    r
        The run.
    out
        The sweep folder.
    retry_failed
        Rerun a run recorded as failed (otherwise it is kept).

    Returns
    -------
    tuple of (bool, str, dict or None)
        Whether it must run, why it is damaged ("" when it is not), the summary of a run that
        is kept.
    """
    if r.error:
        return False, "", None
    d = out / r.dirname
    if not d.exists():
        return True, "", None
    state, summary = run_state(d)
    if state == "complete":
        ok, why = verify_run(d, r.overrides, r.run_id)
        return (False, "", summary) if ok else (True, why, None)
    if state == "failed" and not retry_failed:
        return False, "", summary
    if state == "incomplete" and summary is None:
        _, why = summary_and_why(d)
        if why != "no summary.json":
            return True, why, None
    return True, "", None


def resumed_spec(spec: SweepSpec, out: Path) -> SweepSpec:
    """``spec`` resuming the sweep recorded in ``out/sweep.yaml``: the same sweep (the same
    fingerprint), whose runs keep the folders sweep.yaml lists (a grown sweep's are not all
    those :func:`mmctl.study.spec.build_sweep` names), or a sweep that only grows it (more
    seeds, more values: :func:`mmctl.study.spec.grow`).

    Parameters
    ----------
    spec
        The sweep as defined now.
    out
        The sweep folder, holding a sweep.yaml.

    Returns
    -------
    SweepSpec
        ``spec`` with the recorded runs' folders.

    Raises
    ------
    RunError
        When sweep.yaml does not read, or the definition changed otherwise than by growing.
    """
    old = read_sweep_yaml(out / "sweep.yaml")
    if old.get("fingerprint") == spec.fingerprint:
        with contextlib.suppress(SweepChangedError):
            spec = grow(spec, old)
        return spec
    try:
        return grow(spec, old)
    except SweepChangedError as exc:
        raise RunError(f"the sweep definition changed since {out} was started (fingerprint "
                       f"{old.get('fingerprint')} there, {spec.fingerprint} now: {exc}): "
                       "--resume only completes the same sweep or grows it (adds runs, "
                       "keeps every run's resolved config); choose another --out") from None
