"""Reference for pruning: the unpatched model with explicit masks hiding the pruned keys."""

from contextlib import contextmanager

import torch

from jnd_patch.hooks import compat


@contextmanager
def hide_keys(decoder: torch.nn.Module, pruned: torch.Tensor, prune_layer: int, start: int, causal: bool):
    """Every attention of ``decoder`` (eager) gets an additive mask that, from ``prune_layer`` on,
    hides the visual keys ``start + pruned`` — in the prefill and in every decode step."""
    past = {"len": 0}

    def before_decoder(module, args, kwargs):
        past["len"] = compat.cache_length(compat.find_cache(kwargs))

    def before_attention(module, args, kwargs, layer):
        hidden = kwargs.get("hidden_states", args[0] if args else None)
        n = hidden.shape[1]
        total = past["len"] + n
        allowed = torch.ones(n, total, dtype=torch.bool)
        if causal:
            allowed = torch.arange(total)[None, :] <= torch.arange(past["len"], total)[:, None]
        if layer >= prune_layer:
            allowed[:, start + pruned] = False
        kwargs["attention_mask"] = torch.zeros(1, 1, n, total).masked_fill(~allowed, torch.finfo(hidden.dtype).min)
        return args, kwargs

    hooks = [decoder.register_forward_pre_hook(before_decoder, with_kwargs=True)]
    hooks += [
        layer.self_attn.register_forward_pre_hook(lambda m, a, k, i=i: before_attention(m, a, k, i), with_kwargs=True)
        for i, layer in enumerate(decoder.layers)
    ]
    try:
        yield
    finally:
        for h in hooks:
            h.remove()
