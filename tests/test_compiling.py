"""compile_method: every model instance gets its own dynamo cache, so many compiled models in one
process stay compiled. (With a shared code object, instances whose guards differ, like models of
other sizes, precisions or presets, are entries of one cache, and past ``recompile_limit`` of them
dynamo runs eager.)"""

from __future__ import annotations

import torch
from torch._dynamo.utils import counters

from sb3_drdt3.compiling import compile_method


class Tiny(torch.nn.Module):
    def __init__(self, power: int) -> None:
        super().__init__()
        self.lin = torch.nn.Linear(4, 4)
        self.power = power  # (a Python int the graph specialises on: each instance needs its own graph)

    def act(self, x: torch.Tensor, scale: float = 2.0) -> torch.Tensor:
        return torch.relu(self.lin(x)) ** self.power * scale


def _graphs_compiled(compile_fn, n: int) -> tuple[int, list[torch.Tensor], list[torch.Tensor]]:
    """Compile ``n`` fresh instances' ``act`` with ``compile_fn``; return the number of new graphs and the
    compiled and eager outputs."""
    before = counters["stats"]["unique_graphs"]
    x = torch.randn(3, 4)
    got, want = [], []
    for power in range(1, n + 1):
        model = Tiny(power)
        got.append(compile_fn(model.act)(x))
        want.append(model.act(x))
    return counters["stats"]["unique_graphs"] - before, got, want


def test_each_instance_gets_its_own_cache():
    torch._dynamo.reset()
    with torch._dynamo.config.patch(recompile_limit=2):  # (dynamo's own patcher: its config is not a plain module)
        shared, _, _ = _graphs_compiled(torch.compile, 3)
        own, got, want = _graphs_compiled(compile_method, 3)
    torch._dynamo.reset()
    assert shared == 2  # the control: the third instance of a shared code object runs eager
    assert own == 3  # every instance compiled
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w)
    model = Tiny(1)
    assert compile_method(model.act)(torch.ones(1, 4), scale=3.0).shape == (1, 4)  # defaults and kwargs kept
