"""The patched modules keep transformers' contract, ``remove()`` undoes everything, refusals change nothing.

- a forward hook on ``self_attn`` (as kvpress registers) gets the module's tuple and can read
  ``output[1]``; the hook runs on the plugin's own (shorter) rows;
- the module's ``scaling`` and the ``position_embeddings`` the model passes are honoured
  (transformers >= 4.48 reads both; 4.40 has neither, and so has nothing to honour);
- ``remove()`` on OFT restores every module, also through accelerate's ``_old_forward``;
- a refused call (padded mask, non-empty cache at prefill, a projector of another grid) leaves
  the episode as it was: the next step compresses against the step before it, exactly.
"""

from __future__ import annotations

import inspect

import pytest
import torch

import jnd_patch
from jnd_patch import InputError
from jnd_patch.families.architectures import SmallOFT, SmallOpenVLA
from jnd_patch.hooks import compat
from jnd_patch.testing import random_pixel_values

ATOL = 1e-5
NEW_ATTENTION = not compat.ATTENTION_RETURNS_CACHE  # the attention reads ``scaling`` / ``position_embeddings``


def run(vla, ids, pv):
    return vla.predict_action_tokens(ids, pv)


def test_a_forward_hook_on_self_attn_reads_output_1_under_the_patch(vla, ids, frames, vanilla, estimator):
    """kvpress's hooks read ``output[1]`` (and ``kwargs``): the structure must be the module's own.
    Catches: a bare tensor returned, or the attention called around ``self_attn`` (no hook run)."""
    attn = vla.language_model.model.layers[5].self_attn
    seen: list[tuple] = []

    def hook(module, args, kwargs, output):
        hidden = kwargs.get("hidden_states", args[0] if args else None)
        seen.append((type(output), len(output), output[1] is None, output[0].shape, hidden.shape[1]))

    handle_hook = attn.register_forward_hook(hook, with_kwargs=True)
    try:
        run(vla, ids, frames[0])
        unpatched = seen[0]
        seen.clear()
        with jnd_patch.apply(vla, estimator, ratio=0.6) as handle:
            run(vla, ids, frames[0])
            seen.clear()
            _, log = run(vla, ids, frames[0])
            rows_left = ids.shape[1] + 1 + 256 - handle.last_step.reused[max(j for j in handle.last_step.reused
                                                                                  if j <= 5)]
    finally:
        handle_hook.remove()
    patched = seen[0]
    assert patched[:3] == unpatched[:3]  # same tuple type and length, output[1] readable (None as with SDPA)
    assert patched[3][1] == patched[4] == rows_left < unpatched[4]  # the hook saw the plugin's shorter rows
    assert torch.allclose(log, vanilla[0][1], atol=ATOL)


def _rescaled(factor: float) -> SmallOpenVLA:
    vla = SmallOpenVLA(seed=0)
    for layer in vla.language_model.model.layers:
        layer.self_attn.scaling = factor * layer.self_attn.head_dim ** -0.5
    return vla


@pytest.mark.parametrize("policy", ["strict_guarded", "budgeted"])
def test_the_modules_scaling_is_honoured(ids, frames, estimator, eager_vla, policy):
    """A module with another ``scaling`` (transformers >= 4.48 multiplies q @ k^T by it): the patched
    model equals the unpatched one with the same scaling, and the recorded attention is the module's.
    Catches: SDPA / the recording run with the default 1/sqrt(head_dim)."""
    vla = _rescaled(3.0)
    ref = [run(vla, ids, pv) for pv in frames[:2]]
    if NEW_ATTENTION:  # else the version ignores ``scaling`` and the test checks the default only
        assert not torch.allclose(ref[0][1], run(SmallOpenVLA(seed=0), ids, frames[0])[1], atol=1e-3)
    with jnd_patch.apply(vla, estimator, policy=policy, ratio=0.5, ranker="fastv") as handle:
        run(vla, ids, frames[0])
        _, log = run(vla, ids, frames[0])
        step = handle.last_step
    assert (step.pruned or max(step.reused.values())) == 128
    if policy == "strict_guarded":  # the same frame: reuse is exact
        assert torch.allclose(log, ref[0][1], atol=ATOL)
    eager = SmallOpenVLA(config=eager_vla.language_model.config, seed=0)
    eager.load_state_dict(vla.state_dict())
    for a, b in zip(eager.language_model.model.layers, vla.language_model.model.layers, strict=True):
        a.self_attn.scaling = b.self_attn.scaling
    full = torch.cat([ids, torch.full_like(ids[:, :1], 29871)], dim=1)
    with torch.no_grad():
        out = eager.language_model(inputs_embeds=eager.embed(full, frames[0]), output_attentions=True)
    last_row = out.attentions[0][0, :, -1, 1:257].mean(0)  # FastV's row at layer K-1 = 0
    assert torch.allclose(step.scores, -last_row, atol=1e-6)


@pytest.mark.skipif(not NEW_ATTENTION, reason="transformers < 4.48 passes no position_embeddings to the layers")
def test_the_position_embeddings_the_model_passes_are_used(ids, frames, estimator):
    """A layer given other ``position_embeddings`` (here: every position shifted by 7) computes with them,
    patched or not. Catches: the plugin recomputing RoPE itself and ignoring the argument."""
    vla = SmallOpenVLA(seed=0)
    decoder = vla.language_model.model

    def shifted(module, args, kwargs):
        n = kwargs["position_embeddings"][0].shape[1]
        start = compat.cache_length(compat.find_cache(kwargs)) + 7
        hidden = args[0] if args else kwargs["hidden_states"]
        kwargs["position_embeddings"] = compat.rotary_cos_sin(decoder, hidden,
                                                              torch.arange(start, start + n)[None])
        return args, kwargs

    hooks = [layer.register_forward_pre_hook(shifted, with_kwargs=True) for layer in decoder.layers]
    try:
        ref = run(vla, ids, frames[0])
        assert not torch.allclose(ref[1], run(SmallOpenVLA(seed=0), ids, frames[0])[1], atol=1e-4)
        with jnd_patch.apply(vla, estimator, ratio=0.6) as handle:
            run(vla, ids, frames[0])
            tok, log = run(vla, ids, frames[0])
            assert max(handle.last_step.reused.values()) == round(0.6 * 256)
    finally:
        for h in hooks:
            h.remove()
    assert torch.equal(tok, ref[0]) and torch.allclose(log, ref[1], atol=ATOL)


@pytest.mark.parametrize("policy", ["strict_guarded", "budgeted"])
def test_remove_on_oft_restores_every_module_also_through_accelerate(oft_estimators, oft_inputs, policy):
    """Beyond ``forward``: instance attributes, hooks and accelerate's ``_old_forward`` are the originals."""
    from accelerate.hooks import ModelHook, add_hook_to_module, remove_hook_from_module

    ids, frames, proprio = oft_inputs
    oft = SmallOFT(seed=0)
    calls = []

    class Count(ModelHook):
        def pre_forward(self, module, *args, **kwargs):
            calls.append(1)
            return args, kwargs

    wrapped = [oft.language_model.model.layers[3], oft.language_model.model.layers[3].self_attn]
    for module in wrapped:
        add_hook_to_module(module, Count())
    old_forwards = [module._old_forward for module in wrapped]
    attrs = [dict(m.__dict__) for m in oft.modules()]
    hooks = [(dict(m._forward_pre_hooks), dict(m._forward_hooks)) for m in oft.modules()]
    with torch.no_grad():
        ref = oft(ids, frames[0], proprio).actions
        handle = jnd_patch.apply(oft, oft_estimators[2], policy=policy, ratio=0.5)
        assert all(module._old_forward is not old for module, old in zip(wrapped, old_forwards, strict=True))
        n = len(calls)
        oft(ids, frames[0], proprio)
        oft(ids, frames[0], proprio)
        assert len(calls) > n  # accelerate's hook still runs around our forward
        handle.remove()
        assert [dict(m.__dict__) for m in oft.modules()] == attrs
        assert [(dict(m._forward_pre_hooks), dict(m._forward_hooks)) for m in oft.modules()] == hooks
        assert all(module._old_forward is old for module, old in zip(wrapped, old_forwards, strict=True))
        assert torch.equal(oft(ids, frames[0], proprio).actions, ref)
    for module in wrapped:
        remove_hook_from_module(module)
        assert module.forward.__func__ is type(module).forward  # accelerate restored the original
        assert "_old_forward" not in module.__dict__


def _padded(vla, ids, embeds):
    mask = torch.ones(embeds.shape[:2], dtype=torch.long)
    mask[0, -1] = 0
    vla.language_model(inputs_embeds=embeds, attention_mask=mask)


def _filled_cache(vla, ids, embeds):
    cache = compat.output_cache(vla.language_model(inputs_embeds=embeds[:, :3], use_cache=True))
    vla.language_model(inputs_embeds=embeds, use_cache=True, **{compat.CACHE_KWARG: cache})


def _static_cache(vla, ids, embeds):
    from transformers.cache_utils import StaticCache

    config, n = vla.language_model.config, embeds.shape[1] + 8
    if "max_batch_size" in inspect.signature(StaticCache).parameters:  # transformers 4.40
        cache = StaticCache(config, 1, n, "cpu", embeds.dtype)
    else:
        cache = StaticCache(config=config, max_cache_len=n)
    # unrefused, 4.40.1 fails inside the cache ("cache_position is a required argument") and 5.27.1
    # with a mask of the wrong size: drop the refusal in PatchHandle._before_decoder to see them
    vla.language_model(inputs_embeds=embeds, use_cache=True, **{compat.CACHE_KWARG: cache})


def _other_grid(vla, ids, embeds):
    run(vla, ids, random_pixel_values(0, views=2))  # 512 visual tokens for a 256-token layout


REFUSALS = {
    "padded mask": (_padded, "padded inputs are not supported"),
    "non-empty cache": (_filled_cache, "must start from an empty KV cache"),
    "fixed-size cache": (_static_cache, "a StaticCache cannot take a compressed prefill"),
    "grid mismatch": (_other_grid, "projector gave 512 visual tokens, the layout expects 256"),
}


@pytest.mark.parametrize("name", sorted(REFUSALS))
@pytest.mark.parametrize("policy", ["strict_guarded", "budgeted"])
def test_a_documented_refusal_changes_nothing(vla, ids, frames, vanilla, estimator, name, policy):
    call, message = REFUSALS[name]
    with torch.no_grad():  # outside the patch: the backbone's images would count as the next step's
        embeds = vla.embed(torch.cat([ids, torch.full_like(ids[:, :1], 29871)], dim=1), frames[0])
    with torch.no_grad(), jnd_patch.apply(vla, estimator, policy=policy, ratio=0.5) as handle:
        run(vla, ids, frames[0])
        state = handle.state
        kept = ({i: k.clone() for i, (k, _) in state.kv.items()}, state.step, state.prev_frames,
                state.prev_action_attention)
        with pytest.raises(InputError, match=message):
            call(vla, ids, embeds)
        assert handle.last_step is None and state.step == kept[1] and state.prev_frames is kept[2]
        assert state.kv.keys() == kept[0].keys() and all(torch.equal(state.kv[i][0], k) for i, k in kept[0].items())
        assert state.prev_action_attention is kept[3]
        tok, log = run(vla, ids, frames[0])  # the episode goes on from the step before the refusal
        step = handle.last_step
    assert step.step == kept[1] and (step.pruned or max(step.reused.values())) == 128
    if policy == "strict_guarded":
        assert torch.equal(tok, vanilla[0][0]) and torch.allclose(log, vanilla[0][1], atol=ATOL)
