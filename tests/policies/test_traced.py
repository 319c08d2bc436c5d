"""Traced inference graphs (:mod:`policies.traced`) on real LeRobot ACT and Diffusion policies: the same
actions as the eager networks, the eager network wherever the graph does not apply, the module tree
untouched outside a call."""

from __future__ import annotations

import logging

import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.factory import get_policy_class
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from policies.recipes import TrainSettings, lerobot_config
from policies.traced import TracedNetwork, standing_in, traced_networks

N_STATE, N_ENV, N_ACTION = 14, 9, 7


def _policy(kind: str):
    torch.manual_seed(0)
    inputs = {
        OBS_STATE: PolicyFeature(FeatureType.STATE, (N_STATE,)),
        OBS_ENV_STATE: PolicyFeature(FeatureType.ENV, (N_ENV,)),
    }
    outputs = {ACTION: PolicyFeature(FeatureType.ACTION, (N_ACTION,))}
    s = TrainSettings(chunk_size=2, n_action_steps=2, obs_steps=1, unet_dims=(64,), inference_steps=3)
    cfg = lerobot_config(kind, inputs, outputs, s)
    return get_policy_class(cfg.type)(cfg).eval()


def _observations(count: int, batch: int = 1) -> list[dict[str, torch.Tensor]]:
    g = torch.Generator().manual_seed(1)
    shapes = {OBS_STATE: N_STATE, OBS_ENV_STATE: N_ENV}
    return [{k: torch.randn(batch, n, generator=g) for k, n in shapes.items()} for _ in range(count)]


def _actions(policy, observations, networks) -> list[torch.Tensor]:
    policy.reset()
    torch.manual_seed(2)  # Diffusion draws its noise from the global generator
    out = []
    with torch.inference_mode():
        for obs in observations:
            with standing_in(networks):
                out.append(policy.select_action(dict(obs)))
    return out


@pytest.mark.parametrize("kind", ["act", "diffusion"])
def test_the_traced_network_gives_the_eager_actions_and_leaves_the_policy_as_it_was(kind):
    policy = _policy(kind)
    keys = list(policy.state_dict())
    observations = _observations(12)
    eager = _actions(policy, observations, [])
    networks = traced_networks(policy)
    assert len(networks) == 1
    owner, name, stand_in = networks[0]
    traced = _actions(policy, observations, networks)
    assert stand_in.traced, "the graph was not used"
    assert all(torch.equal(a, b) for a, b in zip(eager, traced, strict=True))
    assert getattr(owner, name) is stand_in.network and list(policy.state_dict()) == keys
    assert not policy.training and not stand_in.network.training


def test_a_call_with_other_shapes_runs_the_eager_network():
    policy = _policy("diffusion")
    networks = traced_networks(policy)
    _actions(policy, _observations(2), networks)  # traced at batch 1
    stand_in = networks[0][2]
    x = torch.randn(3, 2, N_ACTION)
    t = torch.full((3,), 5, dtype=torch.long)
    cond = torch.randn(3, N_STATE + N_ENV)
    with torch.inference_mode():
        assert torch.equal(stand_in(x, t, global_cond=cond), stand_in.network(x, t, global_cond=cond))
    assert stand_in.traced


def test_under_autograd_the_stand_in_runs_the_network_with_its_gradients():
    policy = _policy("act")
    networks = traced_networks(policy)
    _actions(policy, _observations(1), networks)
    stand_in = networks[0][2]
    with standing_in(networks):
        policy.train()
        assert stand_in.network.training
        actions, _ = policy.model(_observations(1)[0])
    assert actions.requires_grad and policy.model is stand_in.network


class _Untraceable(torch.nn.Module):
    def forward(self, x):
        if torch.jit.is_tracing():
            raise RuntimeError("no graph of this one")
        return 2 * x


class _Counting(torch.nn.Module):
    """Adds how often it was called: a Python-side state a graph bakes in as a constant."""

    def __init__(self):
        super().__init__()
        self.calls = 0

    def forward(self, x):
        self.calls += 1
        return x + self.calls


@pytest.mark.parametrize("network", [_Untraceable(), _Counting()], ids=["fails-to-trace", "differs"])
def test_a_graph_that_cannot_stand_in_leaves_the_eager_network_in_place(network, caplog):
    stand_in = TracedNetwork(network.eval())
    x = torch.ones(2)
    with torch.inference_mode(), caplog.at_level(logging.WARNING, logger="policies.traced"):
        first = stand_in(x)
        second = stand_in(x)
    assert not stand_in.traced and "eagerly" in caplog.text
    if isinstance(network, _Counting):
        assert torch.equal(first, x + 1) and torch.equal(second, x + 3)  # the trace itself called it once
    else:
        assert torch.equal(first, 2 * x) and torch.equal(second, 2 * x)


def test_policies_without_a_known_network_get_no_stand_in():
    assert traced_networks(torch.nn.Linear(2, 2)) == []
