"""The step benchmark runs, and its fresh-setup baseline reaches the same decisions."""

import re

from filter.cli import main as cli_main
from tests.conftest import CONFIGS


def test_bench_step_reports_modes_and_identical_baseline(capsys):
    assert cli_main(["bench-step", str(CONFIGS / "cartpole.yaml"), "--steps", "3000"]) == 0
    out = capsys.readouterr().out
    shares = dict(re.findall(r"(pass|project|fallback) (\d+\.\d)%", out))
    assert float(shares["pass"]) > 5 and float(shares["project"]) > 5, out
    agree = float(re.search(r"modes agree on (\d+\.\d+)%", out).group(1))
    diff = float(re.search(r"max \|command difference\| (\S+)", out).group(1))
    assert agree == 100.0 and diff < 1e-4, out
    assert "fresh setup" in out and "faster" in out
