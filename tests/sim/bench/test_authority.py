"""The push-authority split on real PyBullet episodes and the real LP."""

import json

import numpy as np
import pandas as pd

from filter import load_config
from filter.coverage import Coverage
from filter.design import Design
from sim.bench.authority import authority, format_authority
from sim.bench.cli import main
from sim.bench.matrix import config_file


def test_split_counts_the_fallback_steps_and_checks_them_with_the_lp(tmp_path):
    """One LQR push episode per filter on the tight cart-pole: the counts are the traces' fallback steps,
    and the LP's verdict on each is the filter's own horizon's."""
    r = authority(tmp_path, "cartpole_tight", ["lqr"], seeds=1, steps=240, progress=False)
    on, onestep = r["filters"]["on"], r["filters"]["on_onestep"]
    assert on["episodes"] == onestep["episodes"] == 1
    for c in (on, onestep):
        assert 0 <= c["beyond_authority"] <= c["fallback"] <= 240
        assert c["within_authority"] == c["fallback"] - c["beyond_authority"]
    assert onestep["fallback"] > on["fallback"]  # the predictive filter certifies where S does not
    # an independent recount of one trace with the LP
    cfg = load_config(config_file("cartpole_tight"))
    d = Design.from_config(cfg)
    trace = pd.read_parquet(tmp_path / "traces" / "cartpole_tight__lqr__on__push__0.parquet")
    states = trace.loc[trace["mode"] == "fallback", [f"x_{n}" for n in d.state_names]].to_numpy()
    reach = Coverage(cfg, cfg.barrier.horizon, cfg.barrier.hold)
    assert sum(not reach.controllable(np.asarray(x) - d.x_goal) for x in states) == on["beyond_authority"]
    assert "within authority" in format_authority(r)


def test_cli_writes_the_split(tmp_path, capsys):
    out = tmp_path / "a"
    assert main(["authority", "--policies", "lqr", "--seeds", "1", "--steps", "60", "--out", str(out)]) == 0
    r = json.loads((out / "authority.json").read_text())
    assert r["seeds"] == 1 and set(r["filters"]) == {"on", "on_onestep"}
    assert "cut (one-step / predictive)" in capsys.readouterr().out
