"""CUDA-graph replay of the structure UNet (DualDiff refine step; latency only, same numbers as eager).

The SD-Turbo-size UNet is launch-bound at one denoising step (its time hardly changes from batch 1 to 6), so
replaying a captured graph removes most of its cost. One graph is captured per input signature (latent shape,
attention mode, appearance-token shapes); inputs are copied into the graph's static tensors before each replay.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Callable

import torch

UNetFn = Callable[[torch.Tensor, "dict[str, torch.Tensor] | None"], torch.Tensor]


class _Captured:
    def __init__(self, graph, latents, tokens, output) -> None:
        self.graph, self.latents, self.tokens, self.output = graph, latents, tokens, output


class UNetGraphs:
    """Captured graphs of `fn(latents, tokens) -> eps`, most recently used first, at most `max_graphs`."""

    def __init__(self, max_graphs: int = 4, warmup: int = 2) -> None:
        self.max_graphs = max_graphs
        self.warmup = warmup
        self._graphs: OrderedDict[tuple, _Captured] = OrderedDict()

    def clear(self) -> None:
        self._graphs.clear()

    def __len__(self) -> int:
        return len(self._graphs)

    @staticmethod
    def _key(latents: torch.Tensor, tokens: dict[str, torch.Tensor] | None, tag: tuple) -> tuple:
        token_sig = tuple((k, tuple(v.shape), v.dtype) for k, v in tokens.items()) if tokens else ()
        return (tuple(latents.shape), latents.dtype, latents.device, tag, token_sig)

    def run(
        self, fn: UNetFn, latents: torch.Tensor, tokens: dict[str, torch.Tensor] | None, tag: tuple = ()
    ) -> torch.Tensor:
        key = self._key(latents, tokens, tag)
        captured = self._graphs.get(key)
        if captured is None:
            captured = self._capture(fn, latents, tokens)
            self._graphs[key] = captured
            while len(self._graphs) > self.max_graphs:
                self._graphs.popitem(last=False)
        else:
            self._graphs.move_to_end(key)
            captured.latents.copy_(latents)
            if tokens:
                for name, value in tokens.items():
                    if captured.tokens[name] is not value:
                        captured.tokens[name].copy_(value)
        captured.graph.replay()
        # The static output is overwritten by the next replay; callers get their own tensor.
        return captured.output.clone()

    def _capture(self, fn: UNetFn, latents: torch.Tensor, tokens: dict[str, torch.Tensor] | None) -> _Captured:
        static_latents = latents.clone()
        static_tokens = {k: v.clone() for k, v in tokens.items()} if tokens else None
        side = torch.cuda.Stream(device=latents.device)
        side.wait_stream(torch.cuda.current_stream(latents.device))
        with torch.cuda.stream(side):
            for _ in range(self.warmup):
                fn(static_latents, static_tokens)
        torch.cuda.current_stream(latents.device).wait_stream(side)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            output = fn(static_latents, static_tokens)
        return _Captured(graph, static_latents, static_tokens, output)
