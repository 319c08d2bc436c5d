"""The evidence record of a benchmark run, rebuilt from its folder: ``summary.json``
(:mod:`sim.bench.summary`), ``plots/*.png`` (:mod:`sim.bench.plots`) and ``report.md``
(:mod:`sim.bench.text`, from the Jinja2 templates), which reads on its own.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sim.bench import plots, text
from sim.bench.matrix import RunConfig
from sim.bench.summary import summarize

__all__ = ["build", "extras"]


def _write(path: Path, content: str) -> None:
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    tmp.write_text(content)
    os.replace(tmp, path)


def build(
    run_dir: str | Path,
    skipped: Sequence[str] = (),
    session_wall_s: float | None = None,
    interrupted: bool = False,
) -> dict[str, Any]:
    """Rebuild ``summary.json``, the plots and ``report.md`` of ``run_dir``; returns the summary."""
    run_dir = Path(run_dir).resolve()
    summary = summarize(run_dir, skipped=skipped, session_wall_s=session_wall_s, interrupted=interrupted)
    cfg = RunConfig.from_dict(summary["config"])
    drawn = plots.draw(run_dir, summary, cfg)
    _write(run_dir / "summary.json", json.dumps(summary, indent=1))
    _write(run_dir / "report.md", text.markdown(summary, cfg, drawn))
    return summary


def extras(out: Path) -> str:
    """Plots and ``report.md`` of a standalone ``safety-bench pid`` / ``sweep`` folder; returns the text."""
    out_dir = out / "plots"
    out_dir.mkdir(exist_ok=True)
    drawn = {}
    for name, draw in (("pid", plots.plot_pid), ("sweep", plots.plot_sweep), ("blend", plots.plot_blend)):
        if (out / f"{name}.json").exists():
            drawn[name] = draw(json.loads((out / f"{name}.json").read_text()), out_dir)
    md = text.extras_text(out, drawn)
    _write(out / "report.md", md)
    return md
