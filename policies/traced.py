"""Traced inference graphs of LeRobot's networks, for one observation at a time on the CPU.

LeRobot's ACT and Diffusion policies spend most of a CPU inference of one observation in Python, not in
kernels: the push Diffusion's U-Net makes ~70 module calls per denoising pass and ACT's ``select_action``
walks every module twice (``eval()``). A TorchScript trace of the network runs the same ATen kernels
without that overhead. On the 2400 periods of a nominal push episode (one thread), measured side by side
on the same states, the policy's CPU time fell 8.4 → 5.0 s (Diffusion) and 6.5 → 2.7 s (ACT), and every
action was bit for bit the one of the eager network.

:class:`TracedNetwork` stands in for the network inside one ``select_action`` call
(:func:`standing_in`); it traces the network at its first call and checks that the graph gives that
call's eager output exactly. A call with other input shapes, other non-tensor arguments, autograd on,
the network in training mode, or a graph that failed its check runs the eager network, so the stand-in
never changes an output. Outside the call the policy's module tree is untouched: training, saving and
loading see the eager network only.

TorchScript is deprecated upstream in favour of ``torch.export`` and ``torch.compile``; neither serves
here: the exported graph of the Diffusion U-Net ran slower than the eager network (10.1 s against 8.4 s
on the same episode), and ``torch.compile`` needs a C++ toolchain and a compilation in every worker.
"""

from __future__ import annotations

import contextlib
import logging
import warnings
from collections.abc import Iterator, Sequence
from typing import Any, NamedTuple

import torch

__all__ = ["NETWORKS", "TracedNetwork", "standing_in", "traced_networks"]

log = logging.getLogger(__name__)

#: Where each LeRobot policy type keeps the network its ``select_action`` runs: attribute paths.
NETWORKS: dict[str, tuple[str, ...]] = {"act": ("model",), "diffusion": ("diffusion", "unet")}

_TENSOR = object()  # the place of a tensor in a call's or an output's skeleton


class _Node(NamedTuple):
    """A container in a skeleton: its type and its items (a dict's as ``(key, skeleton)`` pairs)."""

    kind: type
    items: tuple[Any, ...]


def _split(tree: Any, tensors: list[torch.Tensor]) -> Any:
    """The skeleton of ``tree``: its tensors replaced by a marker (and appended to ``tensors`` in order),
    its dicts, tuples and lists by :class:`_Node`, any other value kept."""
    if isinstance(tree, torch.Tensor):
        tensors.append(tree)
        return _TENSOR
    if isinstance(tree, dict):
        return _Node(dict, tuple((k, _split(v, tensors)) for k, v in tree.items()))
    if isinstance(tree, (tuple, list)):
        return _Node(type(tree), tuple(_split(v, tensors) for v in tree))
    return tree


def _join(skeleton: Any, tensors: Iterator[torch.Tensor]) -> Any:
    """The tree of :func:`_split`'s ``skeleton`` with its tensors taken from ``tensors`` in order."""
    if skeleton is _TENSOR:
        return next(tensors)
    if isinstance(skeleton, _Node):
        if skeleton.kind is dict:
            return {k: _join(v, tensors) for k, v in skeleton.items}
        return skeleton.kind(_join(v, tensors) for v in skeleton.items)
    return skeleton


class _Positional(torch.nn.Module):
    """The network as a function of a call's tensors only (what ``torch.jit.trace`` takes), returning the
    output's tensors; the call's skeleton is fixed, the output's is recorded in ``output``."""

    def __init__(self, network: torch.nn.Module, call: Any) -> None:
        super().__init__()
        self.network = network
        self.call = call
        self.output: Any = None

    def forward(self, *tensors: torch.Tensor) -> tuple[torch.Tensor, ...]:
        args, kwargs = _join(self.call, iter(tensors))
        out: list[torch.Tensor] = []
        self.output = _split(self.network(*args, **kwargs), out)
        return tuple(out)


class TracedNetwork(torch.nn.Module):
    """A network's stand-in: its graph traced at the first call, the network itself when that graph
    does not apply.

    Parameters
    ----------
    network
        The eager network (a child module: the policy reads its device and dtype off its parameters).
    """

    def __init__(self, network: torch.nn.Module) -> None:
        super().__init__()
        self.network = network
        # a tuple: the graph as a module attribute would be a second child holding the same parameters
        self._graph: tuple[torch.jit.ScriptModule, ...] = ()
        self._signature: Any = None
        self._output: Any = None
        self._usable = True  # False once tracing or the graph's check failed

    @property
    def traced(self) -> bool:
        """Whether the graph stands in (traced and checked); False before the first call and after a
        failed trace or check, when every call runs the eager network."""
        return self._usable and bool(self._graph)

    def train(self, mode: bool = True) -> TracedNetwork:
        """Set the mode; the network's modules are walked only if the network is not in it already (ACT's
        ``select_action`` sets eval mode twice per call)."""
        self.training = mode
        if self.network.training != mode:
            self.network.train(mode)
        return self

    def forward(self, *args: Any, **kwargs: Any) -> Any:
        network = self.network
        if not self._usable or network.training or torch.is_grad_enabled():
            return network(*args, **kwargs)
        tensors: list[torch.Tensor] = []
        call = _split((args, kwargs), tensors)
        signature = (call, tuple((t.shape, t.dtype, t.device) for t in tensors))
        if not self._graph:
            return self._trace(call, signature, tensors, args, kwargs)
        if signature != self._signature:
            return network(*args, **kwargs)
        return _join(self._output, iter(self._graph[0](*tensors)))

    def _trace(
        self,
        call: Any,
        signature: Any,
        tensors: Sequence[torch.Tensor],
        args: tuple[Any, ...],
        kwargs: dict[str, Any],
    ) -> Any:
        expected = self.network(*args, **kwargs)
        positional = _Positional(self.network, call)
        try:
            with torch.inference_mode(False), torch.no_grad(), warnings.catch_warnings():
                # the trace's own notes (shapes read as constants, TorchScript's deprecation): the call's
                # shapes are part of the signature every later call is checked against
                warnings.simplefilter("ignore")
                inputs = tuple(t.clone() for t in tensors)
                graph = torch.jit.trace(positional, inputs, check_trace=False)
                got = graph(*inputs)
        except Exception as exc:  # noqa: BLE001 - any failure to trace leaves the eager network in place
            log.warning("tracing %s failed (%s): it runs eagerly", type(self.network).__name__, exc)
            self._usable = False
            return expected
        out: list[torch.Tensor] = []
        if _split(expected, out) != positional.output or not all(map(torch.equal, out, got)):
            name = type(self.network).__name__
            log.warning("the traced %s differs from the eager one: it runs eagerly", name)
            self._usable = False
            return expected
        self._graph, self._signature, self._output = (graph,), signature, positional.output
        return expected


def traced_networks(policy: torch.nn.Module) -> list[tuple[torch.nn.Module, str, TracedNetwork]]:
    """Stand-ins for the network(s) of a LeRobot policy (:data:`NETWORKS`; none for other types), as
    ``(owner, attribute, stand-in)`` for :func:`standing_in`."""
    path = NETWORKS.get(getattr(getattr(policy, "config", None), "type", None), ())
    if not path:
        return []
    owner = policy
    for name in path[:-1]:
        owner = getattr(owner, name)
    return [(owner, path[-1], TracedNetwork(getattr(owner, path[-1])))]


@contextlib.contextmanager
def standing_in(networks: Sequence[tuple[torch.nn.Module, str, TracedNetwork]]) -> Iterator[None]:
    """Within the block, each owner's attribute is its stand-in; afterwards the eager network again."""
    for owner, name, stand_in in networks:
        setattr(owner, name, stand_in)
    try:
        yield
    finally:
        for owner, name, stand_in in networks:
            setattr(owner, name, stand_in.network)
