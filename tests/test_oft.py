"""OpenVLA-OFT on the tiny OFT-shaped model: layout, bidirectional attention, exact KV reuse."""

import pytest
import torch

import jnd_patch
from jnd_patch import EstimatorConfig, JNDEstimator, JNDPatchError, UnsupportedModelError, VisualLayout
from jnd_patch.families.architectures import SmallOFT, SmallOpenVLA, small_llama_config
from jnd_patch.families.openvla import ACTION_SLOTS, EMPTY_TOKEN, frames_to_pixel_values
from jnd_patch.hooks import compat
from jnd_patch.layout import resolve_model
from jnd_patch.testing import moving_object_frames, prompt_ids, random_pixel_values, random_proprio

ATOL = 1e-5
N_VIS = 512
OFT_LAYOUT = VisualLayout(start=1, grid=(16, 16), views=2, text_start_offset=1, text_end_offset=57,
                          action_slots=56, bidirectional=True, backbone="openvla_oft")


@pytest.fixture(scope="module")
def oft() -> SmallOFT:
    return SmallOFT(seed=0)


@pytest.fixture(scope="module")
def est2() -> JNDEstimator:
    torch.manual_seed(2)
    return JNDEstimator(EstimatorConfig(dim=64, views=2, reduction=8, backbone="openvla_oft")).eval()


@pytest.fixture(scope="module")
def ids() -> torch.Tensor:
    return prompt_ids(12, seed=1)


@pytest.fixture(scope="module")
def frames() -> list[torch.Tensor]:
    return [random_pixel_values(seed, views=2) for seed in range(2)]


@pytest.fixture(scope="module")
def proprio() -> torch.Tensor:
    return random_proprio(0)


@pytest.fixture(scope="module")
def vanilla(oft, ids, frames, proprio):
    """Unpatched output for each frame."""
    return [run(oft, ids, pv, proprio) for pv in frames]


def run(model, ids, pv, proprio):
    with torch.no_grad():
        return model(ids, pv, proprio)


def seq_len(ids: torch.Tensor) -> int:
    return ids.shape[1] + 1 + N_VIS + 1 + ACTION_SLOTS + 1  # prompt, 29871, visual, proprio, slots, </s>


def test_layout_is_recognised(oft, est2, ids, frames, proprio):
    assert resolve_model(oft, None).layout == OFT_LAYOUT
    with jnd_patch.apply(oft, est2, ratio=0.5) as handle:
        assert handle.layout == OFT_LAYOUT
    assert resolve_model(SmallOpenVLA(seed=0), None).layout.backbone == "openvla"  # not mistaken for OFT
    # the layout describes the real sequence: slots are the zeroed embeddings, proprio right after the patches
    with torch.no_grad():
        embeds = oft.embed(torch.cat([ids, torch.full_like(ids[:, :1], EMPTY_TOKEN)], dim=1), frames[0], proprio)
        prop = oft.proprio_projector(proprio[None])[0]
    n = embeds.shape[1]
    assert n == seq_len(ids)
    slots = OFT_LAYOUT.action_positions(n)
    assert slots.tolist() == list(range(n - 57, n - 1))
    assert torch.all(embeds[0, slots] == 0)
    assert embeds[0, -1].abs().sum() > 0 and embeds[0, OFT_LAYOUT.text_positions(n)].abs().sum(-1).min() > 0
    assert torch.equal(embeds[0, OFT_LAYOUT.end], prop)


def test_declared_layout_wins_and_is_checked(est2):
    model = SmallOFT(seed=0)
    model.jnd_layout = jnd_patch.VisualLayout(start=1, grid=(16, 16), views=2, text_end_offset=57,
                                              action_slots=56, bidirectional=True, backbone="openvla_oft")
    assert resolve_model(model, None).layout.text_start_offset == 0
    model.jnd_layout = "oft"
    with pytest.raises(UnsupportedModelError, match="jnd_layout is a str"):
        jnd_patch.apply(model, est2)


def test_bidirectional_attention_is_real(oft, ids, frames, proprio, vanilla):
    """A late token changes early positions; the default causal mask would give other outputs."""
    ids2 = ids.clone()
    ids2[0, -1] = 4242
    out2 = run(oft, ids2, frames[0], proprio)
    early = slice(0, N_VIS + 2)  # BOS, visual, proprio
    assert not torch.allclose(vanilla[0].last_hidden_state[0, early], out2.last_hidden_state[0, early], atol=1e-4)
    with torch.no_grad():
        full = torch.cat([ids, torch.full_like(ids[:, :1], EMPTY_TOKEN)], dim=1)
        embeds = oft.embed(full, frames[0], proprio)
        causal = oft.language_model.model(inputs_embeds=embeds, use_cache=False).last_hidden_state
        explicit = oft.language_model.model(inputs_embeds=embeds, attention_mask=compat.full_attention_mask(embeds),
                                            use_cache=False).last_hidden_state
    assert torch.equal(explicit, vanilla[0].last_hidden_state)
    assert not torch.allclose(causal[0, 0], explicit[0, 0], atol=1e-3)


def test_eager_attention_reads_the_mask_the_same_way(ids, frames, proprio, vanilla):
    eager = SmallOFT(config=small_llama_config(attn="eager"), seed=0)
    out = run(eager, ids, frames[0], proprio)
    assert torch.allclose(out.last_hidden_state, vanilla[0].last_hidden_state, atol=ATOL)


def test_action_chunk_shapes_and_gradients(oft, ids, frames, proprio, vanilla):
    chunk = oft.action_chunk(ids, frames[0], proprio)
    assert chunk.shape == (1, 8, 7) and chunk.requires_grad
    chunk.square().sum().backward()
    assert oft.projector.fc1.weight.grad.abs().sum() > 0
    assert oft.proprio_projector.fc1.weight.grad.abs().sum() > 0
    oft.zero_grad(set_to_none=True)
    actions = oft.predict_action(ids, frames[0], proprio)
    assert actions.shape == (8, 7) and actions.dtype.name == "float64"
    assert torch.allclose(torch.from_numpy(actions), vanilla[0].actions[0].double())
    assert not torch.allclose(vanilla[0].actions, vanilla[1].actions, atol=1e-4)  # the frame matters


def test_projector_hook_perturbs_the_visual_tokens(oft, ids, frames, proprio, vanilla):
    """Estimator training perturbs ``projector``'s output with a forward hook; it must reach the actions."""
    hook = oft.projector.register_forward_hook(lambda m, a, out: out + 0.5 * torch.randn_like(out))
    try:
        out = run(oft, ids, frames[0], proprio)
    finally:
        hook.remove()
    assert not torch.allclose(out.actions, vanilla[0].actions, atol=1e-4)


def test_bidirectional_attention_kept_under_reuse(oft, est2, ids, frames, proprio):
    """Under reuse a late token still changes the BOS output, and the output is the unpatched one."""
    ids2 = ids.clone()
    ids2[0, -1] = 4242
    outs = []
    for prompt in (ids, ids2):
        ref = run(oft, prompt, frames[0], proprio)
        with jnd_patch.apply(oft, est2, ratio=0.6) as handle:
            run(oft, prompt, frames[0], proprio)
            out = run(oft, prompt, frames[0], proprio)
            assert max(handle.last_step.reused.values()) == round(0.6 * N_VIS)
        assert torch.allclose(out.last_hidden_state, ref.last_hidden_state, atol=ATOL)
        outs.append(out.last_hidden_state[0, 0])
    assert not torch.allclose(outs[0], outs[1], atol=1e-4)


def test_proprio_token_is_recomputed(oft, est2, ids, frames, proprio):
    """Same frame, new proprio: the proprio position's output follows the new state, not the stale one."""
    pos = OFT_LAYOUT.end
    with jnd_patch.apply(oft, est2, ratio=0.8) as handle:
        first = run(oft, ids, frames[0], proprio)
        second = run(oft, ids, frames[0], random_proprio(5))
        assert max(handle.last_step.reused.values()) == round(0.8 * N_VIS)
        selected = handle.last_step.selected
    assert not torch.allclose(first.last_hidden_state[0, pos], second.last_hidden_state[0, pos], atol=1e-4)
    # reused visual positions carry the previous step's output; the slots are recomputed
    assert torch.equal(second.last_hidden_state[0, 1 + selected], first.last_hidden_state[0, 1 + selected])
    slots = OFT_LAYOUT.action_positions(first.last_hidden_state.shape[1])
    assert not torch.allclose(first.last_hidden_state[0, slots], second.last_hidden_state[0, slots], atol=1e-4)


def test_changed_frame_gives_a_different_chunk(oft, est2, ids, frames, proprio, vanilla):
    rgb = torch.rand(2, 3, 224, 224, generator=torch.Generator().manual_seed(3))
    moved = rgb.clone()
    moved[0, :, :112] = torch.rand(3, 112, 224, generator=torch.Generator().manual_seed(4))
    pv, pv_moved = frames_to_pixel_values(rgb), frames_to_pixel_values(moved)
    ref = run(oft, ids, pv_moved, proprio)
    with jnd_patch.apply(oft, est2, policy="strict_guarded", ratio=0.8) as handle:
        run(oft, ids, pv, proprio)
        out = run(oft, ids, pv_moved, proprio)
        step = handle.last_step
    assert step.reused[max(step.reused)] == round(0.8 * N_VIS)
    assert step.candidates > 0  # the wrist view and the lower half of the primary view are unchanged
    assert not torch.allclose(out.actions, ref.actions, atol=1e-4)  # stale K/V of the old frame were used
    assert not torch.allclose(ref.actions, run(oft, ids, pv, proprio).actions, atol=1e-4)


def test_estimator_must_fit_the_oft_model(oft):
    single = JNDEstimator(EstimatorConfig(dim=64, reduction=8, backbone="openvla_oft"))
    with pytest.raises(JNDPatchError, match="1 view"):
        jnd_patch.apply(oft, single)
    other = JNDEstimator(EstimatorConfig(dim=64, views=2, reduction=8, backbone="openvla"))
    with pytest.raises(JNDPatchError, match="backbone 'openvla'"):
        jnd_patch.apply(oft, other)


def test_a_two_view_estimator_is_cut_to_the_compressed_views(oft, est2, ids, frames, proprio):
    """``compress_views=(1,)`` with an estimator of both views scores view 1 with view 1's weights,
    exactly as an estimator holding that view alone would (catches: view 0's weights, a refusal)."""
    x = torch.randn(1, N_VIS, 64)
    rng = torch.random.get_rng_state()
    one = est2.select_views((1,))
    assert torch.equal(rng, torch.random.get_rng_state())  # no weights drawn: apply leaves the user's RNG alone
    assert one.config.views == 1 and one.views[0] is est2.views[1]  # shared, not copied
    assert not one.training and all(p.device.type == "cpu" for p in one.parameters())
    with torch.no_grad():
        assert torch.equal(one(x[:, 256:]), est2(x)[:, 256:])
    assert est2.select_views((0, 1)) is est2
    with pytest.raises(ValueError, match="distinct indices in 0..1"):
        est2.select_views((2,))
    alone = JNDEstimator(EstimatorConfig(dim=64, views=1, reduction=8, backbone="openvla_oft")).eval()
    alone.views[0].load_state_dict(est2.views[1].state_dict())
    got = {}
    for name, est in (("cut", est2), ("alone", alone)):
        with jnd_patch.apply(oft, est, policy="budgeted", ratio=0.5, compress_views=(1,),
                             prune_first_step=True) as handle:
            run(oft, ids, frames[0], proprio)
            got[name] = handle.last_step.scores
    assert torch.isinf(got["cut"][:256]).all() and torch.isfinite(got["cut"][256:]).all()
    assert torch.equal(got["cut"], got["alone"])


def test_per_view_budget_prunes_each_view_its_share(oft, est2, ids, frames, proprio):
    """``per_view_budget=True``: exactly the budget, half from each camera (a joint ranking need not)."""
    with jnd_patch.apply(oft, est2, policy="budgeted", ratio=0.875, per_view_budget=True,
                         prune_first_step=True) as handle:
        run(oft, ids, frames[0], proprio)
        run(oft, ids, frames[1], proprio)
        pruned = handle.last_step.selected
    assert pruned.numel() == round(0.875 * N_VIS) == handle.last_step.pruned
    assert int((pruned < 256).sum()) == int((pruned >= 256).sum()) == 224
    assert pruned.unique().numel() == pruned.numel()


def test_remove_gives_the_original_back(oft, est2, ids, frames, proprio, vanilla):
    handle = jnd_patch.apply(oft, est2, ratio=0.8)
    run(oft, ids, frames[0], proprio)
    run(oft, ids, frames[1], proprio)
    handle.remove()
    assert not any("forward" in m.__dict__ for m in oft.modules())
    assert torch.equal(run(oft, ids, frames[1], proprio).actions, vanilla[1].actions)


# ---- budgeted pruning on the fixed-offset read-out model ----------------------------------------------


def test_pruning_keeps_the_fixed_offset_readout(oft, ids, frames, proprio):
    """OFT reads actions at fixed offsets: shapes unchanged, ratio 0 identical, pruned rows exact zeros."""
    base = oft(ids, frames[0], proprio)
    with jnd_patch.apply(oft, policy="budgeted", ratio=0.0, ranker="random"):
        assert torch.equal(oft(ids, frames[0], proprio).actions, base.actions)
    with jnd_patch.apply(oft, policy="budgeted", ratio=0.5, ranker="random") as handle:
        oft(ids, frames[0], proprio)
        out = oft(ids, frames[1], proprio)
        step = handle.last_step
    assert out.actions.shape == base.actions.shape and bool(torch.isfinite(out.actions).all())
    assert step.pruned == N_VIS // 2 and bool((step.selected < N_VIS).all())  # never the proprio token
    rows = out.last_hidden_state[0]
    assert bool((rows[1 + step.selected] == 0).all())
    kept = torch.ones(rows.shape[0], dtype=torch.bool)
    kept[1 + step.selected] = False
    assert bool((rows[kept].abs().sum(-1) > 0).all())


# vla_pruner cuts at layer 2: at layer 0 the zeroed action slots have q = 0 and attend uniformly, so
# with the cut at 1 its action level would be constant (left out, noted) and the test would not read it
@pytest.mark.parametrize(("ranker", "cut"), [("jnd", 1), ("vla_pruner", 2)])
@pytest.mark.parametrize("views", [None, (0,)])
def test_pruned_oft_equals_masked_reference(oft, ids, frames, proprio, est2, views, ranker, cut):
    """Bidirectional attention with the pruned keys hidden from layer ``cut`` (1 = the scaled 3) on."""
    from reference import hide_keys

    eager = SmallOFT(config=small_llama_config(attn="eager"), seed=0)
    eager.load_state_dict(oft.state_dict())
    est = est2 if views is None else JNDEstimator(EstimatorConfig(dim=64, views=1, reduction=8, backbone="openvla_oft"))
    episode = [torch.cat([f, f], dim=1) for f in moving_object_frames(2, seed=5, speed=10)]  # both views
    with jnd_patch.apply(oft, est, policy="budgeted", ratio=0.75, compress_views=views, ranker=ranker,
                         prune_layer=cut, scale_layers=False) as handle:
        oft(ids, episode[0], proprio)
        out = oft(ids, episode[1], proprio)
        pruned = handle.last_step.selected
        assert handle.last_step.candidates > 0  # stable patches minus the action-slot-protected ones
        assert ranker != "vla_pruner" or (handle.last_step.note == "" and len(handle.state.action_history) == 1)
    assert pruned.numel() == round(0.75 * (N_VIS if views is None else 256))
    if views == (0,):
        assert bool((pruned < 256).all())  # the wrist view is left untouched
    with torch.no_grad(), hide_keys(eager.language_model.model, pruned, prune_layer=cut, start=1, causal=False):
        ref = eager(ids, episode[1], proprio)
    assert torch.allclose(out.actions, ref.actions, atol=ATOL)
