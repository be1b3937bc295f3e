"""``torch.compile`` per model instance.

Dynamo keeps its compiled code per Python *code object*, with at most ``recompile_limit`` (8) entries,
and every model instance is a new entry (its guards hold the instance). All models share the code
of ``DRDT3.compute_losses`` and ``nn.Module._call_impl``, so the ninth ``compile=True`` model of a
process (a sweep, a benchmark, a study worker) would silently run eager, and a second batch size
would be compiled with dynamic shapes. :func:`compile_method` compiles a copy of the method whose
code object belongs to this instance alone: each model gets its own cache, compiled for its shapes.
"""

from __future__ import annotations

import types
from typing import Any, Callable

import torch


def compile_method(method: Callable[..., Any], **compile_kwargs: Any) -> Callable[..., Any]:
    """``torch.compile(method, **compile_kwargs)`` for a bound ``method``, with its own dynamo cache."""
    func = method.__func__  # type: ignore[attr-defined]
    clone = types.FunctionType(func.__code__.replace(), func.__globals__, func.__name__, func.__defaults__,
                               func.__closure__)
    clone.__kwdefaults__ = func.__kwdefaults__
    clone.__qualname__ = func.__qualname__
    return torch.compile(types.MethodType(clone, method.__self__), **compile_kwargs)  # type: ignore[attr-defined]
