"""Stale-KV reuse on the tiny OpenVLA-shaped model: exactness, budgets, lifecycle, errors."""

import pytest
import torch
from reference import eager_prefill, text_entropy, text_to_vision
from transformers import LlamaForCausalLM

import jnd_patch
from jnd_patch import JNDPatchError, UnsupportedModelError
from jnd_patch import selection as sel
from jnd_patch.families.architectures import SmallOpenVLA, small_llama_config
from jnd_patch.families.openvla import frames_to_pixel_values
from jnd_patch.flops import prefill_flops
from jnd_patch.hooks import compat
from jnd_patch.testing import prompt_ids

ATOL = 1e-5


def run(vla, ids, pv):
    return vla.predict_action_tokens(ids, pv)


def test_reuse_really_uses_stale_kv(vla, ids, frames, vanilla, estimator):
    """After a frame change the reused positions carry the old frame: outputs differ."""
    with jnd_patch.apply(vla, estimator, ratio=0.8) as handle:
        run(vla, ids, frames[0])
        _, log = run(vla, ids, frames[1])
        assert max(handle.last_step.reused.values()) == round(0.8 * 256)
        assert not torch.allclose(log, vanilla[1][1], atol=1e-3)


@pytest.mark.parametrize("schedule", ["uniform", "vla_cache"])
def test_reused_positions_do_no_work(vla, ids, frames, estimator, schedule):
    """From a controlled layer on, the MLP sees only the recomputed positions (the entropy schedule's
    per-layer counts too)."""
    seen: dict[int, int] = {}
    layers = vla.language_model.model.layers
    hooks = [
        layer.mlp.register_forward_hook(lambda m, a, o, i=i: seen.setdefault(i, a[0].shape[1]))
        for i, layer in enumerate(layers)
    ]
    try:
        with jnd_patch.apply(vla, estimator, ratio=0.6, schedule=schedule) as handle:
            run(vla, ids, frames[0])
            if schedule == "vla_cache":  # the tiny model's entropy is flat (noise); one falling with depth
                handle.state.prev_entropy = torch.linspace(5.0, 1.0, handle.state.prev_entropy.numel())
            seen.clear()
            run(vla, ids, frames[0])
            reused = handle.last_step.reused
    finally:
        for h in hooks:
            h.remove()
    seq = ids.shape[1] + 1 + 256  # prompt + empty token + visual
    if schedule == "vla_cache":  # the schedule gives shallower layers fewer reused tokens
        assert len(set(reused.values())) == len(reused)
    first = min(reused)
    for i in range(len(layers)):
        expect = seq if i < first else seq - reused[max(j for j in reused if j <= i)]
        assert seen[i] == expect, (i, seen[i], expect)


def test_causality_kept_under_reuse(vla, ids, frames, estimator):
    """Changing the last prompt token changes no earlier position's logits (same selection)."""
    ids2 = ids.clone()
    ids2[0, -1] = 4242
    outs, selected = [], []
    for prompt in (ids, ids2):
        with jnd_patch.apply(vla, estimator, ratio=0.6) as handle, torch.no_grad():
            vla(ids, pixel_values=frames[0])
            outs.append(vla(prompt, pixel_values=frames[0]).logits[0])
            selected.append(handle.last_step.selected)
    assert torch.equal(selected[0], selected[1]) and selected[0].numel() == round(0.6 * 256)
    n = ids.shape[1] + 256  # every position before the changed token
    assert torch.allclose(outs[0][: n - 1], outs[1][: n - 1], atol=ATOL)
    assert not torch.allclose(outs[0][-1], outs[1][-1], atol=1e-4)


def test_recorded_attention_and_entropy_are_the_unpatched_models(vla, eager_vla, ids, frames, estimator):
    """What the next step reads, against the UNPATCHED eager model's ``output_attentions``: the text-to-vision
    attention at the protection layer (15 -> 6 of 12) and the per-layer text-row entropy from layer 1 on.
    Catches: another layer, rows or head reduction recorded; entropy of the wrong layers."""
    with jnd_patch.apply(vla, estimator, ratio=0.6) as handle:
        run(vla, ids, frames[0])  # a full step: the unpatched model computes the same attention
        attention, entropy = handle.state.prev_attention, handle.state.prev_entropy
        # a compressed step on the same frame (stale K/V == fresh): its text rows are fewer than its
        # keys, with the masks built once per forward, and must record the same attention
        run(vla, ids, frames[0])
        assert max(handle.last_step.reused.values()) > 0
        again = handle.state.prev_attention, handle.state.prev_entropy
    out = eager_prefill(eager_vla, ids, frames[0])
    text = handle.layout.text_positions(out.attentions[0].shape[-1])
    for att, ent in ((attention, entropy), again):
        assert torch.allclose(att, text_to_vision(out, 6, text), atol=1e-6)
        assert not torch.allclose(att, text_to_vision(out, 5, text), atol=1e-4)
        assert torch.allclose(ent, text_entropy(out, range(1, 12), text), atol=1e-5)


@pytest.mark.parametrize("ratio", [0.3, 0.6, 0.9])
def test_strict_guarded_exact_budget_and_guard(vla, eager_vla, ids, estimator, ratio):
    """The guard is the top ``guard_size`` of the previous (full) step's text-to-vision attention of the
    unpatched model; never reused; exact budget, schedule non-decreasing."""
    # a partially changed frame, so candidates exist but fall short
    rgb = torch.rand(1, 3, 224, 224, generator=torch.Generator().manual_seed(7))
    rgb2 = rgb.clone()
    rgb2[:, :, :112] = torch.rand(1, 3, 112, 224, generator=torch.Generator().manual_seed(8))
    seq = [frames_to_pixel_values(rgb), frames_to_pixel_values(rgb2), frames_to_pixel_values(rgb)]
    budget = round(ratio * 256)
    with jnd_patch.apply(vla, estimator, policy="strict_guarded", ratio=ratio) as handle:
        for prev, pv in zip(seq[:-1], seq[1:], strict=True):
            handle.reset()
            run(vla, ids, prev)
            run(vla, ids, pv)
            step = handle.last_step
            assert step.reused[max(step.reused)] == budget
            counts = [step.reused[i] for i in sorted(step.reused)]
            assert counts == sorted(counts)
            out = eager_prefill(eager_vla, ids, prev)
            prev_attn = text_to_vision(out, 6, handle.layout.text_positions(out.attentions[0].shape[-1]))
            guard = sel.top_indices(prev_attn, sel.guard_size(256, budget, 0.1))
            assert torch.equal(step.guard, guard)
            assert guard.numel() > 0
            assert not torch.isin(step.selected, guard).any()
            assert step.selected.unique().numel() == budget


def test_soft_reuses_only_candidates(vla, eager_vla, ids, estimator):
    """Candidates = stable patches (cosine >= 0.996, top 130) minus the top 120 of the unpatched model's
    text-to-vision attention of the previous step."""
    rgb = torch.rand(1, 3, 224, 224, generator=torch.Generator().manual_seed(3))
    rgb2 = rgb.clone()
    rgb2[:, :, 100:] = 0.5
    with jnd_patch.apply(vla, estimator, policy="soft", ratio=0.8, ranker="vla_cache") as handle:
        run(vla, ids, frames_to_pixel_values(rgb))
        run(vla, ids, frames_to_pixel_values(rgb2))
        step = handle.last_step
    out = eager_prefill(eager_vla, ids, frames_to_pixel_values(rgb))
    prev_attn = text_to_vision(out, 6, handle.layout.text_positions(out.attentions[0].shape[-1]))
    sim = sel.patch_similarity(rgb2[0], rgb[0], 14)
    cand = sel.set_difference(sel.stable_set(sim, 0.996, 130), sel.top_indices(prev_attn, 120))
    assert step.candidates == cand.numel() > 0
    assert torch.equal(torch.sort(step.protected).values, torch.sort(sel.top_indices(prev_attn, 120)).values)
    assert set(step.selected.tolist()) <= set(cand.tolist())
    assert max(step.reused.values()) == min(cand.numel(), round(0.8 * 256))
    assert step.fallback == 0


def test_empty_candidate_set_does_not_crash(vla, ids, frames, vanilla, estimator):
    with jnd_patch.apply(vla, estimator, policy="soft", ratio=0.6) as handle:
        run(vla, ids, frames[0])
        tok, log = run(vla, ids, frames[1])  # every patch changed: nothing is stable
        assert handle.last_step.candidates == 0
        assert sum(handle.last_step.reused.values()) == 0
        assert torch.allclose(log, vanilla[1][1], atol=ATOL)


def test_reset_makes_next_step_full(vla, ids, frames, vanilla, estimator):
    with jnd_patch.apply(vla, estimator, ratio=0.8) as handle:
        run(vla, ids, frames[0])
        run(vla, ids, frames[0])
        assert max(handle.last_step.reused.values()) > 0
        handle.reset()
        assert handle.last_step is None and not handle.state.kv
        _, log = run(vla, ids, frames[1])
        assert sum(handle.last_step.reused.values()) == 0
        assert handle.last_step.relative_flops == 1.0
        assert torch.allclose(log, vanilla[1][1], atol=ATOL)


def test_remove_restores_everything(ids, frames, estimator):
    vla = SmallOpenVLA(seed=0)
    before = {id(m): dict(m.__dict__) for m in vla.modules()}
    hooks_before = [(len(m._forward_pre_hooks), len(m._forward_hooks)) for m in vla.modules()]
    ref = run(vla, ids, frames[0])
    handle = jnd_patch.apply(vla, estimator, ratio=0.6)
    assert "forward" in vla.language_model.model.layers[3].__dict__
    run(vla, ids, frames[0])
    run(vla, ids, frames[1])
    jnd_patch.remove(vla)
    assert not handle.active
    for m in vla.modules():
        assert set(m.__dict__) == set(before[id(m)]), type(m)
        assert "forward" not in m.__dict__
    assert hooks_before == [(len(m._forward_pre_hooks), len(m._forward_hooks)) for m in vla.modules()]
    out = run(vla, ids, frames[0])
    assert torch.equal(out[1], ref[1])
    jnd_patch.apply(vla, estimator, ratio=0.6).remove()  # can be applied again


def test_apply_twice_is_an_error(vla, estimator):
    with jnd_patch.apply(vla, estimator):
        with pytest.raises(JNDPatchError, match="already applied"):
            jnd_patch.apply(vla, estimator)
        with pytest.raises(JNDPatchError, match="already applied"):
            jnd_patch.apply(vla.language_model, estimator, layout=jnd_patch.VisualLayout())
    with pytest.raises(JNDPatchError, match="not applied"):
        jnd_patch.remove(vla)


@pytest.mark.parametrize("ratio", [-0.1, 1.0, 1.5, "0.5"])
def test_bad_ratio(vla, estimator, ratio):
    with pytest.raises(JNDPatchError, match=r"ratio must be (in \[0, 1\)|a real number)"):
        jnd_patch.apply(vla, estimator, ratio=ratio)


def test_bad_names(vla, estimator):
    with pytest.raises(JNDPatchError, match="unknown policy"):
        jnd_patch.apply(vla, estimator, policy="aggressive")
    with pytest.raises(JNDPatchError, match="unknown ranker"):
        jnd_patch.apply(vla, estimator, ranker="magic")
    with pytest.raises(JNDPatchError, match="unknown option"):
        jnd_patch.apply(vla, estimator, tua=0.9)
    with pytest.raises(JNDPatchError, match="needs an estimator"):
        jnd_patch.apply(vla, None, ranker="jnd")


def test_wrong_estimator_for_model(vla):
    wide = jnd_patch.JNDEstimator(jnd_patch.EstimatorConfig(dim=128, reduction=8))
    with pytest.raises(JNDPatchError, match="hidden size 64"):
        jnd_patch.apply(vla, wide)
    dual = jnd_patch.JNDEstimator(jnd_patch.EstimatorConfig(dim=64, reduction=8, views=2))
    with pytest.raises(JNDPatchError, match="2 view"):
        jnd_patch.apply(vla, dual)
    oft = jnd_patch.JNDEstimator(jnd_patch.EstimatorConfig(dim=64, reduction=8, backbone="openvla-oft"))
    with pytest.raises(JNDPatchError, match="backbone 'openvla-oft'"):
        jnd_patch.apply(vla, oft)


def test_batch_larger_than_one(vla, ids, frames, estimator):
    with jnd_patch.apply(vla, estimator, ratio=0.5):
        with pytest.raises(JNDPatchError, match="batch size 2"):
            vla(ids.repeat(2, 1), pixel_values=frames[0].repeat(2, 1, 1, 1))


def test_padded_prompts_and_a_filled_cache_at_prefill_are_refused(vla, ids, frames, estimator):
    embeds = vla.embed(ids, frames[0])
    with torch.no_grad(), jnd_patch.apply(vla, estimator, ratio=0.5) as handle:
        mask = torch.ones(embeds.shape[:2], dtype=torch.long)
        mask[0, -1] = 0
        with pytest.raises(JNDPatchError, match="padded inputs are not supported"):
            vla.language_model(inputs_embeds=embeds, attention_mask=mask)
        cache = compat.output_cache(vla.language_model(inputs_embeds=embeds[:, :3], use_cache=True))
        with pytest.raises(JNDPatchError, match="must start from an empty KV cache"):
            vla.language_model(inputs_embeds=embeds, use_cache=True, **{compat.CACHE_KWARG: cache})
        assert handle.last_step is None


def test_unsupported_architecture(estimator):
    with pytest.raises(UnsupportedModelError, match="not an OpenVLA-style VLA"):
        jnd_patch.apply(torch.nn.Linear(2, 2), estimator)
    with pytest.raises(UnsupportedModelError, match="no Llama decoder"):
        jnd_patch.apply(torch.nn.Linear(2, 2), estimator, layout=jnd_patch.VisualLayout())

    class NotLlama(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.vision_backbone = self.projector = torch.nn.Identity()
            self.language_model = torch.nn.Linear(2, 2)

    with pytest.raises(UnsupportedModelError, match="Llama decoders"):
        jnd_patch.apply(NotLlama(), estimator)


def test_unsupported_transformers_version(vla, estimator, monkeypatch):
    from packaging.version import Version

    from jnd_patch.hooks import compat

    monkeypatch.setattr(compat, "VERSION", Version("4.38.2"))
    with pytest.raises(UnsupportedModelError, match="4.38.2 is not supported"):
        jnd_patch.apply(vla, estimator)
    monkeypatch.setattr(compat, "VERSION", Version("4.45.0"))
    with pytest.warns(UserWarning, match="tested with transformers 4.40.1 and 5.27.1"):
        jnd_patch.apply(vla, estimator).remove()


def test_plain_llama_with_explicit_layout(estimator):
    """Any Llama-based VLA: visual tokens described by a VisualLayout, frames via set_frame."""
    torch.manual_seed(0)
    lm = LlamaForCausalLM(small_llama_config()).eval()
    layout = jnd_patch.VisualLayout(start=2, grid=(16, 16))
    embeds = torch.randn(1, 2 + 256 + 12, 64) * 0.02
    frame = torch.rand(3, 224, 224)
    with torch.no_grad():
        ref = lm(inputs_embeds=embeds).logits
        with jnd_patch.apply(lm, estimator, ratio=0.7, layout=layout) as handle:
            with pytest.raises(JNDPatchError, match="no camera frame"):
                lm(inputs_embeds=embeds)
            handle.set_frame(frame)
            lm(inputs_embeds=embeds)
            handle.set_frame(frame)
            out = lm(inputs_embeds=embeds).logits
            assert max(handle.last_step.reused.values()) == round(0.7 * 256)
    assert torch.allclose(out, ref, atol=ATOL)


def test_accelerate_hooked_model_keeps_working(ids, frames, estimator):
    from accelerate.hooks import ModelHook, add_hook_to_module, remove_hook_from_module

    vla = SmallOpenVLA(seed=0)
    calls = []

    class Count(ModelHook):
        def pre_forward(self, module, *args, **kwargs):
            calls.append(1)
            return args, kwargs

    layer = vla.language_model.model.layers[5]
    add_hook_to_module(layer, Count())
    ref = run(vla, ids, frames[0])
    with jnd_patch.apply(vla, estimator, ratio=0.6):
        n = len(calls)
        run(vla, ids, frames[0])
        out = run(vla, ids, frames[0])
        assert len(calls) > n  # accelerate's hook still runs around our forward
    assert torch.allclose(out[1], ref[1], atol=ATOL)
    remove_hook_from_module(layer)
    assert layer.forward.__func__ is type(layer).forward  # accelerate restored the original
    assert torch.equal(run(vla, ids, frames[0])[1], ref[1])


@pytest.mark.parametrize("schedule", ["uniform", "vla_cache"])
def test_relative_flops_reported(vla, ids, frames, estimator, schedule):
    """VLA-Cache's formula over the rows each layer computes: full up to the first controlled layer, then
    ``seq - reused[deepest controlled layer <= i]``. Catches a count off by a layer or the wrong n."""
    with jnd_patch.apply(vla, estimator, ratio=0.8, schedule=schedule) as handle:
        run(vla, ids, frames[0])
        assert handle.last_step.relative_flops == 1.0
        run(vla, ids, frames[0])
        step = handle.last_step
    cfg = vla.language_model.config
    seq = ids.shape[1] + 1 + 256
    reused = step.reused
    assert sorted(reused) == [1, 2, 3, 4] and reused[4] == round(0.8 * 256)
    rows = [seq - max([reused[j] for j in reused if j <= i], default=0) for i in range(cfg.num_hidden_layers)]
    expected = prefill_flops(rows, cfg.hidden_size, cfg.intermediate_size) / prefill_flops(
        [seq] * cfg.num_hidden_layers, cfg.hidden_size, cfg.intermediate_size)
    assert step.relative_flops == pytest.approx(expected, rel=1e-12)
    assert step.relative_flops < 0.5


def test_hf_generate_drives_the_patch(vla, ids, frames, estimator):
    """transformers' own generate (1 prefill + one-token steps on its cache), as OpenVLA's predict_action."""
    prompt = torch.cat([ids, torch.full_like(ids[:, :1], 29871)], dim=1)
    with torch.no_grad():
        embeds = vla.embed(prompt, frames[0])
    kwargs = dict(inputs_embeds=embeds, attention_mask=torch.ones(embeds.shape[:2], dtype=torch.long),
                  max_new_tokens=7, min_new_tokens=7, do_sample=False, pad_token_id=0)
    ref = vla.language_model.generate(**kwargs)
    with jnd_patch.apply(vla, estimator, ratio=0.6) as handle:
        for _ in range(2):
            handle.set_frame(handle.layout.frames(frames[0]))
            out = vla.language_model.generate(**kwargs)
        assert handle.last_step.reused[max(handle.last_step.reused)] == round(0.6 * 256)
    assert out.shape[-1] >= 7
    assert torch.equal(out, ref)


def test_reset_seed_restarts_the_random_order(vla, ids, frames, estimator):
    with jnd_patch.apply(vla, estimator, ratio=0.6, ranker="random") as handle:
        picks = []
        for seed in (None, 5, None):
            handle.reset(seed)
            run(vla, ids, frames[0])
            run(vla, ids, frames[1])
            picks.append(handle.last_step.selected)
    assert torch.equal(picks[0], picks[2]) and not torch.equal(picks[0], picks[1])


def test_a_new_prompt_length_carries_only_the_visual_rows_over(vla, ids, frames, estimator):
    """The store is full-length; a prompt of another length reuses its visual rows only. Visual
    tokens precede the prompt in a causal model, so with an unchanged frame the step is exact."""
    longer, same_length = prompt_ids(27, seed=3), prompt_ids(20, seed=4)
    assert not torch.equal(same_length, ids)
    with jnd_patch.apply(vla, estimator, ratio=0.8) as handle:
        run(vla, ids, frames[0])
        first_len = next(iter(handle.state.kv.values()))[0].shape[2]
        for prompt, length in ((same_length, first_len), (longer, first_len + 7)):  # fast path, then the slow
            tok, log = run(vla, prompt, frames[0])
            assert max(handle.last_step.reused.values()) == round(0.8 * 256)
            assert next(iter(handle.state.kv.values()))[0].shape[2] == length  # the store follows the prompt
            expect = run_unpatched(handle, vla, prompt, frames[0])
            assert torch.equal(tok, expect[0]) and torch.allclose(log, expect[1], atol=ATOL)


def run_unpatched(handle, vla, prompt, pv):
    with handle.disabled():
        return run(vla, prompt, pv)


def test_the_layer_schedule_does_not_depend_on_the_ranker(vla, ids, frames, estimator):
    """VLA-Cache's entropy schedule splits one budget over the controlled layers; a ranker reading
    layer K-1 attention (fastv) must get the same split as one reading none (random), else a ranker
    comparison under reuse compares two schedules. Records entropy from min(first controlled layer,
    protection layer) for every ranker; taking the ranker's layer into that min (as it once did) moves
    the min-max normalisation and fails here."""
    reused, entropies = {}, {}
    for ranker in ("random", "fastv"):
        with jnd_patch.apply(vla, estimator, ratio=0.6, ranker=ranker, schedule="vla_cache") as handle:
            run(vla, ids, frames[0])
            entropies[ranker] = handle.state.prev_entropy.clone()
            run(vla, ids, frames[1])
            reused[ranker] = dict(handle.last_step.reused)
    assert torch.equal(entropies["random"], entropies["fastv"])
    assert reused["random"] == reused["fastv"] and len(set(reused["random"].values())) > 1
