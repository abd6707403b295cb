"""Per-query measurements of a rollout: latency, prefill FLOPs, the achieved compression ratio.

Latency is that of one model query (``policy.predict``: preprocessing, forward(s), decoding):
CUDA events on a GPU, ``time.perf_counter`` wall clock on a CPU. FLOPs are the decoder-prefill
FLOPs of VLA-Cache's formula (``jnd_patch.flops``): the vanilla count for the prefill length
seen by a pre-hook on the decoder, times the step's ``relative_flops``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import torch
from torch import nn

from ..flops import prefill_flops
from ..layout import VisualLayout, resolve_model
from ..state import StepReport

T = TypeVar("T")
TIMING_NAMES = {"cuda_events": "CUDA events (GPU)", "wall_clock": "wall clock (CPU, time.perf_counter)"}


class QueryTimer:
    """Times one call: CUDA events on a CUDA device, wall clock otherwise (``method`` says which)."""

    def __init__(self, device: torch.device | str) -> None:
        self.device = torch.device(device)
        self.method = "cuda_events" if self.device.type == "cuda" else "wall_clock"

    def __call__(self, fn: Callable[[], T]) -> tuple[T, float]:
        if self.method == "cuda_events":
            with torch.cuda.device(self.device):
                start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
                start.record()
                out = fn()
                end.record()
                end.synchronize()
                return out, float(start.elapsed_time(end))
        t0 = time.perf_counter()
        out = fn()
        return out, (time.perf_counter() - t0) * 1000.0


class PrefillMeter:
    """Records the length of each prefill the decoder runs; gives its vanilla FLOPs."""

    def __init__(self, model: nn.Module, layout: VisualLayout | None = None) -> None:
        resolved = resolve_model(model, layout)
        self.layout = resolved.layout
        decoder = resolved.decoder
        cfg = decoder.config
        self.num_layers, self.hidden, self.intermediate = len(decoder.layers), cfg.hidden_size, cfg.intermediate_size
        self.seq_len: int | None = None
        self._hook = decoder.register_forward_pre_hook(self._before, with_kwargs=True)

    def _before(self, module: nn.Module, args: tuple, kwargs: dict[str, Any]) -> None:
        x = kwargs.get("inputs_embeds")
        if x is None:
            x = kwargs.get("input_ids", args[0] if args else None)
        if x is not None and x.shape[1] >= self.layout.end:  # one-token decode steps are not prefills
            self.seq_len = int(x.shape[1])

    def vanilla_flops(self) -> float:
        if self.seq_len is None:
            return float("nan")
        return prefill_flops([self.seq_len] * self.num_layers, self.hidden, self.intermediate)

    def close(self) -> None:
        self._hook.remove()


@dataclass
class QueryStats:
    latency_ms: float
    prefill_tokens: int | None
    flops: float  # decoder prefill FLOPs of this query
    relative_flops: float
    achieved: float  # visual tokens reused (deepest controlled layer) or pruned, over all visual tokens


def query_stats(report: StepReport | None, latency_ms: float, meter: PrefillMeter) -> QueryStats:
    """What one query cost; ``report`` is ``handle.last_step`` (None without a patch)."""
    rel, achieved = 1.0, 0.0
    if report is not None:
        rel = float(report.relative_flops)
        compressed = max([report.pruned, *report.reused.values()])
        achieved = compressed / report.num_visual if report.num_visual else 0.0
    return QueryStats(latency_ms=latency_ms, prefill_tokens=meter.seq_len, flops=rel * meter.vanilla_flops(),
                      relative_flops=rel, achieved=achieved)
