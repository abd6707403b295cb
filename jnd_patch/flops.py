"""Prefill FLOPs as VLA-Cache reports them (its paper's tables: the prefill only, 32 layers for OpenVLA).

Per layer ``4 n d^2 + 2 n^2 d + 3 n d m`` with ``n`` the tokens that layer computes;
summed over the layers of one prefill. (The attention term uses n^2 even when the
remaining queries attend to all keys: this is the reference formula, kept for
comparability with the paper's tables; vanilla OpenVLA gives 1.864 TFLOPs this way.)
"""

from __future__ import annotations


def prefill_flops(tokens_per_layer: list[int], hidden: int, intermediate: int) -> float:
    d, m = hidden, intermediate
    return float(sum(4 * n * d * d + 2 * n * n * d + 3 * n * d * m for n in tokens_per_layer))


def relative_flops(tokens_per_layer: list[int], seq_len: int, hidden: int, intermediate: int) -> float:
    vanilla = prefill_flops([seq_len] * len(tokens_per_layer), hidden, intermediate)
    return prefill_flops(tokens_per_layer, hidden, intermediate) / vanilla
