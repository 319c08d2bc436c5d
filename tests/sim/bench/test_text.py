"""The report's text comes from templates that hold no parameter of their own."""

from __future__ import annotations

import re
from importlib.resources import files

from sim.bench.text import _spread

TEMPLATES = files("sim.bench") / "templates"


def _prose(template: str) -> str:
    """The template's literal text: Jinja comments, statements and expressions removed."""
    return re.sub(r"\{#.*?#\}|\{%.*?%\}|\{\{.*?\}\}", " ", template, flags=re.S)


def test_templates_ship_and_hold_no_numbers():
    names = sorted(p.name for p in TEMPLATES.iterdir() if p.name.endswith(".j2"))
    assert names == ["extras.md.j2", "report.md.j2", "sections.md.j2"]
    for name in names:
        text = _prose((TEMPLATES / name).read_text())
        # allowed: the "1" of the formulas (1 − γ, 1 − r_on / r_off) and of the OS's "1-min" load average
        numbers = set(re.findall(r"\d+(?:\.\d+)?", text))
        assert numbers <= {"1"}, f"{name} hard-codes {sorted(numbers - {'1'})}"


def test_spread_text():
    assert _spread([0.01] * 3 + [0.0] * 3, ["rad"] * 3 + ["rad/s"] * 3) == "0.01 rad ×3, 0 rad/s ×3"
    assert _spread([0.05, 0.1], ["m", "rad"]) == "0.05 m, 0.1 rad"
