"""Patched Llama decoder-layer and attention forwards (stale-KV reuse and pruning).

During a planned forward, each layer ``i >= plan.first_layer`` runs here instead of in
transformers. KV reuse: positions reused at a controlled layer leave the hidden-state
sequence (no Q/K/V/O/MLP work for them from then on), their keys/values are the
previous step's, and the recomputed positions refresh the store. Pruning: pruned
positions leave the sequence at the pruning layer and never reach the KV cache of the
later layers; the decode steps on that ragged cache run here too, with masks sized to
each layer's cache. A prefill's last layer puts the sequence back into its original
layout. Every other call (unplanned decode steps, early layers, no plan) goes to the
original forward untouched.

The patched attention keeps the module's contract: it is called through ``self_attn(...)``
with the keywords transformers' layer uses (so hooks on ``self_attn`` run and see them),
returns the version's tuple (``compat.attention_output``), and honours the module's
``scaling`` and the ``position_embeddings`` the model passes.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from ..errors import UnsupportedModelError
from ..selection import attention_probs, mean_attention, mean_entropy
from ..state import StepPlan
from . import compat


def layer_forward(layer: nn.Module, idx: int, get_plan: Callable[[], StepPlan | None]):
    """Factory for ``replace_forward``: the decoder-layer forward of layer ``idx``."""

    def make(original: Callable) -> Callable:
        def forward(hidden_states: torch.Tensor, *args: Any, **kwargs: Any) -> Any:
            plan = get_plan()
            if plan is None or idx < plan.first_layer:
                return original(hidden_states, *args, **kwargs)
            if args:
                raise UnsupportedModelError(
                    "decoder layer called with positional arguments (gradient checkpointing?); "
                    "jnd-patch runs at inference only: call model.eval() and disable checkpointing"
                )
            return _layer_step(layer, idx, plan, hidden_states, kwargs)

        return forward

    return make


def attention_forward(attn: nn.Module, idx: int):
    """Factory for ``replace_forward``: the attention forward of layer ``idx``.

    Only a call with ``jnd_plan`` (from ``_layer_step``) runs the plugin's attention; any
    other call is the original's.
    """

    def make(original: Callable) -> Callable:
        def forward(*args: Any, jnd_plan: StepPlan | None = None, **kwargs: Any) -> Any:
            if jnd_plan is None:
                return original(*args, **kwargs)
            hidden = args[0] if args else kwargs.pop("hidden_states")
            return _attention_step(attn, idx, jnd_plan, hidden, kwargs)

        return forward

    return make


def _layer_step(layer: nn.Module, idx: int, plan: StepPlan, hidden: torch.Tensor, kwargs: dict) -> Any:
    deferred = plan.deferred
    if deferred is not None and idx == deferred.layer:  # the selection reads this forward's layer K-1 attention
        plan.deferred = None
        deferred.run(plan)
    if idx in plan.keep_rows:
        hidden = hidden.index_select(1, plan.keep_rows[idx])
    residual = hidden
    cache = compat.find_cache(kwargs)
    attn_out = layer.self_attn(
        hidden_states=layer.input_layernorm(hidden),
        position_embeddings=plan.layer_rope(idx, kwargs.get("position_embeddings")),
        **{compat.ATTENTION_CACHE_KWARG: cache},
        jnd_plan=plan,
    )[0]
    hidden = residual + attn_out
    hidden = hidden + layer.mlp(layer.post_attention_layernorm(hidden))
    if idx == plan.last_layer and plan.prefill:
        hidden = _restore_layout(plan, hidden)
    return compat.layer_output(hidden, kwargs)


def _restore_layout(plan: StepPlan, hidden: torch.Tensor) -> torch.Tensor:
    """Full-length output in the original layout.

    Reused positions get the previous step's last-layer output; pruned positions are
    exact zeros (zero after the final RMSNorm too, zero logits), which no read-out at
    fixed offsets can take for content.
    """
    kept = plan.kept[plan.last_layer]
    if kept.numel() != plan.seq_len:
        full = hidden.new_zeros(hidden.shape[0], plan.seq_len, hidden.shape[-1])
        full.index_copy_(1, kept, hidden)
        reused = plan.reused[plan.last_layer]
        if reused.numel():
            full.index_copy_(1, plan.vis_start + reused, plan.stale_final.index_select(1, reused).to(hidden.dtype))
        hidden = full
    if plan.reusing:
        plan.record.final_visual = hidden[:, plan.vis_start : plan.vis_start + plan.num_visual].detach()
    return hidden


def _merge_stale(fresh: torch.Tensor, stale: torch.Tensor, plan: StepPlan, idx: int) -> torch.Tensor:
    """(B, KV, n, hd) fresh states at the kept positions over the previous step's (B, KV, L, hd).

    The store keeps each layer's full-length K/V, so the merge is one operator: a copy of the
    stored tensor (never written in place: the previous step's cache may still hold it) with the
    fresh rows written over it; every position is kept (fresh) or reused (stale). A prompt of
    another length keeps only the visual rows, whose positions the layout fixes.
    """
    kept = plan.kept[idx]
    if stale.shape[2] != plan.seq_len:
        vis = slice(plan.vis_start, plan.vis_start + plan.num_visual)
        base = fresh.new_zeros(fresh.shape[0], fresh.shape[1], plan.seq_len, fresh.shape[-1])
        base[:, :, vis] = stale[:, :, vis]
        return base.index_copy_(2, kept, fresh)
    return stale.to(fresh.dtype).index_copy(2, kept, fresh)


def _attention_step(attn: nn.Module, idx: int, plan: StepPlan, x: torch.Tensor, kwargs: dict) -> tuple:
    """The attention of layer ``idx`` over the plan's rows and keys; returns the module's tuple."""
    b, n, _ = x.shape
    hd = attn.head_dim
    cache = compat.find_cache(kwargs)
    q = attn.q_proj(x).view(b, n, -1, hd).transpose(1, 2)
    k = attn.k_proj(x).view(b, n, -1, hd).transpose(1, 2)
    v = attn.v_proj(x).view(b, n, -1, hd).transpose(1, 2)
    q, k = compat.apply_rotary_pos_emb(q, k, *kwargs["position_embeddings"])  # _layer_step: this layer's rows
    keys, values = k, v
    if plan.reusing:
        if plan.reused[idx].numel():
            stale_k, stale_v = plan.stale_kv[idx]
            keys, values = _merge_stale(k, stale_k, plan, idx), _merge_stale(v, stale_v, plan, idx)
        if idx >= plan.store_from:  # the store: full length, merge-ready (layers before the first reuse: none)
            plan.record.new_kv[idx] = (keys.detach(), values.detach())
    if cache is not None:
        keys, values = cache.update(keys, values, idx)
    groups = q.shape[1] // keys.shape[1]
    keys, values = compat.repeat_kv(keys, groups), compat.repeat_kv(values, groups)
    scale = compat.attention_scaling(attn)
    mask = plan.mask.get(idx)
    if mask is None:  # rows == keys: causal over the rows (or bidirectional); else one query sees all
        out = F.scaled_dot_product_attention(q, keys, values, is_causal=plan.causal and keys.shape[2] == n,
                                             scale=scale)
    else:
        out = F.scaled_dot_product_attention(q, keys, values, attn_mask=mask, scale=scale)
    _record(plan, idx, q[0].detach(), keys[0].detach(), scale)
    return compat.attention_output(attn.o_proj(out.transpose(1, 2).reshape(b, n, -1)), cache)


def _record(plan: StepPlan, idx: int, q: torch.Tensor, keys: torch.Tensor, scale: float | None) -> None:
    """Attention rows the selection of the next step reads, from q and k (never output_attentions).

    Only layers whose keys are the full sequence record (KV reuse keeps them full; pruning
    records before its cut).
    """
    record = plan.record
    vis = slice(plan.vis_start, plan.vis_start + plan.num_visual)
    kept = plan.kept[idx]
    protect = plan.reusing and idx == plan.protect_layer
    entropy = plan.reusing and plan.record_entropy and idx >= plan.entropy_from
    ranker = idx == plan.ranker_layer
    if idx in plan.text_row_index and (protect or entropy or ranker):
        probs = attention_probs(q[:, plan.text_row_index[idx]], keys, plan.text_bias, scale)
        if entropy:
            record.entropy[idx] = mean_entropy(probs)
        if protect:
            record.protect_attention = probs.mean(dim=(0, 1))[vis]
        if ranker:
            record.ranker_rows["text_rows"] = probs.mean(dim=0)[:, vis]
            last = attention_probs(q[:, -1:], keys, None, scale)  # the last row sees every key
            record.ranker_rows["last_row"] = last.mean(dim=(0, 1))[vis]
            if plan.record_prefill_row:  # all rows are still present at layer K-1 (K = the first compressed layer)
                record.ranker_rows["prefill_row"] = mean_attention(q, keys, kept, plan.causal, scale=scale)[vis]
    rows = plan.action_row_index.get(idx)
    if rows is not None and rows.numel():
        probs = attention_probs(q[:, rows], keys, plan.action_bias, scale)
        total = probs.mean(dim=0)[:, vis].sum(dim=0)
        record.action_sum = total if record.action_sum is None else record.action_sum + total
        record.action_count += rows.numel()
