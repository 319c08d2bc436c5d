"""The record of a run on disk: where run folders go, and reading and writing what is in them.

A run folder holds ``run.json`` (configuration, hash, hashed material), ``episodes.jsonl`` (one line per
finished episode, flushed and fsynced), ``traces/<key>.parquet`` (one per episode, written to a
temporary file and renamed), and what :mod:`sim.bench.report` rebuilds from them. Every write is atomic
or append-only, so a run killed at any point resumes without losing or duplicating an episode: an
episode counts as done when its line is in ``episodes.jsonl`` and its trace exists.

Run folders go to ``--out``, else ``$SAFETY_RUNS``, else ``runs/`` in the working directory (never the
install location).
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

__all__ = [
    "append_record",
    "choose_run_dir",
    "copy_of",
    "json_safe",
    "link_latest",
    "load_episodes",
    "read_trace",
    "repair",
    "runs_root",
    "stamp",
    "write_json",
    "write_trace",
]

log = logging.getLogger(__name__)

STRING_COLUMNS = ("mode", "reason", "solver_status")
INTEGER_COLUMNS = ("wall_ns", "solver_iterations")
BOOL_COLUMNS = ("certified",)  # and every viol_* column


def runs_root() -> Path:
    """Where run folders go: ``$SAFETY_RUNS``, else ``runs/`` in the working directory."""
    return Path(os.environ.get("SAFETY_RUNS", "runs"))


def stamp() -> str:
    """The UTC time as a folder name, e.g. ``20261213T163808Z``."""
    return dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%SZ")


def json_safe(value: Any) -> Any:
    """``value`` with non-finite floats as ``None`` and numpy scalars as Python ones (strict JSON)."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_json(path: Path, data: Any) -> None:
    """Write ``data`` as strict JSON via a temporary file and a rename."""
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    tmp.write_text(json.dumps(json_safe(data), indent=1))
    os.replace(tmp, path)


def write_trace(path: Path, columns: Sequence[str], rows: Sequence[tuple]) -> dict[str, np.ndarray]:
    """Write the rows as parquet via a temporary file and a rename; return the columns as arrays."""
    cols = list(zip(*rows, strict=True)) if rows else [()] * len(columns)
    data = {}
    for name, values in zip(columns, cols, strict=True):
        if name in STRING_COLUMNS:
            data[name] = np.array(values, dtype=str)
        elif name.startswith("viol_") or name in BOOL_COLUMNS:
            data[name] = np.array(values, dtype=bool)
        elif name in INTEGER_COLUMNS:
            data[name] = np.array(values, dtype=np.int64)
        else:
            data[name] = np.array(values, dtype=float)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    pq.write_table(pa.table(data), tmp)
    os.replace(tmp, path)
    return data


def read_trace(path: str | Path, columns: Sequence[str] | None = None) -> dict[str, np.ndarray]:
    """A trace written by :func:`write_trace` (all columns, or ``columns``), as column arrays."""
    table = pq.read_table(path, columns=list(columns) if columns is not None else None)
    return {name: table.column(name).to_numpy(zero_copy_only=False) for name in table.column_names}


def load_episodes(run_dir: str | Path) -> dict[str, dict[str, Any]]:
    """The finished episodes of a run by key (lines of ``episodes.jsonl`` whose trace exists; a torn
    last line from an interrupted write is ignored)."""
    path = Path(run_dir) / "episodes.jsonl"
    out: dict[str, dict[str, Any]] = {}
    if not path.exists():
        return out
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            log.warning("ignoring a torn line in %s", path)
            continue
        if (Path(run_dir) / rec["trace"]).exists():
            out[rec["key"]] = rec
    return out


def repair(run_dir: Path) -> None:
    """Prepare a run folder for resuming: cut a torn last line of ``episodes.jsonl`` (an append
    interrupted mid-write) so the next append starts a fresh line, and remove temporary files left by
    killed writers."""
    path = run_dir / "episodes.jsonl"
    if path.exists():
        data = path.read_bytes()
        if data and not data.endswith(b"\n"):
            with path.open("r+b") as fh:
                fh.truncate(data.rfind(b"\n") + 1)
            log.warning("cut a torn last line from %s", path)
    for tmp in (run_dir / "traces").glob("*.tmp*") if (run_dir / "traces").is_dir() else ():
        tmp.unlink(missing_ok=True)


def copy_of(record: dict[str, Any], spec: Any, trace: str | None = None) -> dict[str, Any]:
    """The record of episode ``spec`` (a :class:`~sim.bench.matrix.EpisodeSpec`) that the finished
    ``record`` stands for, not run: re-keyed, with ``spec``'s filter and overrides, ``twin_of`` naming
    ``record``, its trace ``record``'s (``trace``: the same file seen from another folder) and no cost of its
    own (``wall_s``, ``cpu_s`` 0)."""
    return record | {
        "key": spec.key,
        "filter": spec.filter,
        "overrides": dict(spec.overrides),
        "trace": trace or record["trace"],
        "twin_of": record["key"],
        "wall_s": 0.0,
        "cpu_s": 0.0,
    }


def append_record(path: Path, record: dict[str, Any]) -> None:
    """Append one episode record as a JSON line, flushed and fsynced."""
    with path.open("a") as fh:
        fh.write(json.dumps(json_safe(record)) + "\n")
        fh.flush()
        os.fsync(fh.fileno())


def choose_run_dir(digest: str, out: Path | None, resume: Path | None) -> Path:
    """``resume``, ``out``, else the newest unfinished ``<runs>/*-<hash>``, else a new timestamped
    folder in :func:`runs_root`."""
    if resume is not None:
        return resume
    if out is not None:
        return out
    short, runs = digest[:8], runs_root()
    unfinished = sorted(
        (
            p
            for p in runs.glob(f"*-{short}")
            if not (p / "summary.json").exists()
            or not json.loads((p / "summary.json").read_text()).get("complete")
        ),
        reverse=True,
    )
    if unfinished:
        log.info("resuming %s", unfinished[0])
        return unfinished[0]
    return runs / f"{stamp()}-{short}"


def link_latest(run_dir: Path) -> None:
    """Point ``<runs>/latest`` at ``run_dir`` when the run folder is in :func:`runs_root` (a real
    folder called ``latest`` is left alone)."""
    runs = runs_root()
    latest = runs / "latest"
    if (latest.is_symlink() or not latest.exists()) and run_dir.resolve().parent == runs.resolve():
        latest.unlink(missing_ok=True)
        latest.symlink_to(run_dir.name)
