"""The ``vla_pruner`` ranker: its pure selection math on hand-made tensors, and what the patch feeds it."""

import math

import pytest
import torch

import jnd_patch
from jnd_patch import SettingsError
from jnd_patch import selection as sel
from jnd_patch.hooks import compat
from jnd_patch.rankers import (
    RankInputs,
    VLAPrunerRanker,
    cosine_distance,
    level_ranks,
    max_min_diversity,
    rank,
    temporal_guide,
    vla_pruner_order,
)
from jnd_patch.testing import moving_object_frames

ATOL = 1e-5


def _inputs(n: int, budget: int | None, seed: int = 0, **extra) -> RankInputs:
    g = torch.Generator().manual_seed(seed)
    return RankInputs(features=torch.randn(n, 8, generator=g), similarity=torch.rand(n, generator=g), estimator=None,
                      score_kind="abs", generator=torch.Generator().manual_seed(seed), budget=budget, **extra)


def _order(scores: torch.Tensor) -> list[int]:
    return sel.top_indices(scores, scores.numel()).tolist()


def _at_angles(degrees: list[float]) -> torch.Tensor:
    rad = torch.tensor(degrees, dtype=torch.float64) * math.pi / 180
    return torch.stack([rad.cos(), rad.sin()], dim=1).float()


# --- pure functions --------------------------------------------------------------------------------


def test_temporal_guide_weights_by_age_newest_heaviest():
    # catches: the public code's pairing (newest weighted decay**(w-1)), an unweighted mean, no normalisation
    history = [torch.eye(3)[i] for i in range(3)]  # oldest (token 0) ... newest (token 2)
    guide = temporal_guide(history, decay=0.5)
    assert torch.allclose(guide, torch.tensor([0.25, 0.5, 1.0]) / 1.75)
    assert temporal_guide(history[-1:], 0.5).tolist() == [0.0, 0.0, 1.0]
    assert temporal_guide(history, 0.0).tolist() == [0.0, 0.0, 1.0]  # decay 0: the newest step alone
    assert temporal_guide([], 0.8) is None


def test_level_ranks_ties_go_to_the_lower_index():
    # catches: ascending ranks, unstable tie order
    assert level_ranks(torch.tensor([0.2, 0.5, 0.2, 0.9])).tolist() == [2, 1, 3, 0]


def test_dual_level_selection_traced_by_hand():
    """keep = 2: TopK semantic {0, 1}, TopK action {1, 4}; the union {0, 1, 4} is one too many, so the
    max-min diversity step keeps 4 (its nearest neighbour is farthest) and then 0 (farthest from 4)."""
    semantic = torch.tensor([0.5, 0.4, 0.3, 0.2, 0.1, 0.0])  # ranks 0 1 2 3 4 5
    action = torch.tensor([0.0, 0.5, 0.1, 0.05, 0.4, 0.3])  # ranks 5 0 3 4 1 2
    features = _at_angles([0, 10, 200, 300, 90, 250])  # 0 and 1 nearly parallel, 4 at a right angle to 0
    order = vla_pruner_order([semantic, action], features, budget=4).tolist()
    # outside the union by (best rank, other rank), worst first: 3 (3, 4), 5 (2, 5), 2 (2, 3);
    # then the union's dropped token 1; then the kept ones in reverse selection order: 0, 4
    assert order == [3, 5, 2, 1, 0, 4]
    # catches a weighted-sum / single-level rule: either keeps {0, 1}, the two top semantic tokens
    assert set(order[4:]) == {0, 4}


def test_kept_set_is_the_union_of_top_k_then_max_min_diverse():
    """For every budget on random inputs: the kept tokens are the union's diverse subset (independently built)."""
    g = torch.Generator().manual_seed(11)
    n = 24
    semantic, action = torch.rand(n, generator=g), torch.rand(n, generator=g)
    features = torch.randn(n, 6, generator=g)
    for budget in range(n + 1):
        order = vla_pruner_order([semantic, action], features, budget)
        assert sorted(order.tolist()) == list(range(n))
        keep = n - budget
        union = torch.unique(torch.cat([sel.top_indices(semantic, keep), sel.top_indices(action, keep)]))
        if union.numel() > keep:
            expected = union[max_min_diversity(cosine_distance(features[union]), keep)]
        else:
            expected = union
        assert set(order[budget:].tolist()) == set(expected.tolist()), budget


def test_tokens_outside_the_union_are_nested_by_best_rank():
    # catches an outside order that is not by best rank: then a smaller budget's union would be cut into
    g = torch.Generator().manual_seed(12)
    semantic, action = torch.rand(30, generator=g), torch.rand(30, generator=g)
    features = torch.randn(30, 4, generator=g)
    best = torch.minimum(level_ranks(semantic), level_ranks(action))
    order = vla_pruner_order([semantic, action], features, budget=20)
    outside = [int(i) for i in order if best[i] >= 10]
    assert order[: len(outside)].tolist() == outside  # all of them come first ...
    assert [int(best[i]) for i in outside] == sorted((int(best[i]) for i in outside), reverse=True)  # ... worst first


def test_one_level_is_its_plain_top_k_order():
    row = torch.tensor([0.3, 0.1, 0.4, 0.2])
    assert vla_pruner_order([row], torch.randn(4, 3), budget=2).tolist() == [1, 3, 0, 2]


def test_ranker_with_both_levels_has_no_notes_and_exact_order():
    semantic = torch.tensor([0.5, 0.4, 0.3, 0.2, 0.1, 0.0])
    action = torch.tensor([0.0, 0.5, 0.1, 0.05, 0.4, 0.3])
    x = _inputs(6, budget=4, prefill_row=semantic, action_guide=action)
    x.features = _at_angles([0, 10, 200, 300, 90, 250])
    assert _order(rank("vla_pruner", x)) == [3, 5, 2, 1, 0, 4]
    assert x.notes == []


def test_first_step_has_no_action_level_and_says_so():
    # catches a silent fallback (no note) and a fallback to random instead of the semantic level
    semantic = torch.tensor([0.3, 0.1, 0.4, 0.2])
    x = _inputs(4, budget=2, prefill_row=semantic)
    assert _order(rank("vla_pruner", x)) == [1, 3, 0, 2]
    assert len(x.notes) == 1 and "vla_pruner" in x.notes[0] and "earlier steps" in x.notes[0]


def test_constant_levels_are_left_out():
    """A constant row holds no ranking; a TopK of it would be the lowest indices (sequence order)."""
    action = torch.tensor([0.1, 0.4, 0.2, 0.3])
    x = _inputs(4, budget=2, prefill_row=torch.full((4,), 0.25), action_guide=action)
    assert _order(rank("vla_pruner", x)) == [0, 2, 3, 1]  # action alone; a constant TopK would keep 0 and 1
    assert "prefill_row is constant" in x.notes[0]
    y = _inputs(4, budget=2, prefill_row=torch.zeros(4), action_guide=torch.ones(4))
    scores = rank("vla_pruner", y)
    assert torch.equal(scores, rank("random", _inputs(4, budget=2)))  # seeded random, as the other rankers
    assert "neither level" in y.notes[-1]


def test_budget_is_checked():
    with pytest.raises(jnd_patch.JNDPatchError, match="budget 5 outside"):
        rank("vla_pruner", _inputs(4, budget=5, prefill_row=torch.rand(4)))


# --- through the patch ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def episode() -> list[torch.Tensor]:
    return moving_object_frames(5, seed=3, speed=10)


@pytest.fixture
def spy(monkeypatch):
    """Records the RankInputs the patch gives the ranker."""
    seen: list[RankInputs] = []
    real = VLAPrunerRanker.score

    def wrapped(self, x: RankInputs) -> torch.Tensor:
        seen.append(x)
        return real(self, x)

    monkeypatch.setattr(VLAPrunerRanker, "score", wrapped)
    return seen


def _eager_action_rows(model, ids, pv, layers: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Unpatched eager model, greedy 7 tokens: (mean over all prefill rows at layer 0, the 7 action
    queries' mean attention over layers < ``layers``), both head-mean, to the 256 visual keys."""
    lm = model.language_model
    full = torch.cat([ids, torch.full_like(ids[:, :1], 29871)], dim=1)
    with torch.no_grad():
        out = lm(inputs_embeds=model.embed(full, pv), output_attentions=True, use_cache=True)
        prefill = out.attentions[0][0].mean(0).mean(0)[1:257]
        rows = [a[0, :, -1, 1:257].mean(0) for a in out.attentions[:layers]]
        nxt = out.logits[:, -1].argmax(-1, keepdim=True)
        for _ in range(6):
            out = lm(input_ids=nxt, output_attentions=True, use_cache=True,
                     **{compat.CACHE_KWARG: compat.output_cache(out)})
            rows += [a[0, :, -1, 1:257].mean(0) for a in out.attentions[:layers]]
            nxt = out.logits[:, -1].argmax(-1, keepdim=True)
    return prefill, torch.stack(rows).mean(0)


@pytest.mark.parametrize(("policy", "layers"), [("strict_guarded", 1), ("budgeted", 1)])
def test_the_ranker_reads_this_forwards_prefill_mean_and_the_smoothed_history(
        vla, eager_vla, ids, episode, estimator, spy, policy, layers):
    """Semantic level = eager layer K-1 attention averaged over all prefill rows; action level = the
    decayed mean of the previous steps' action-query rows (OpenVLA: prefill last row + 6 decode steps).
    Catches: a missing/renamed row, decode steps not recorded under KV reuse, a window not applied."""
    with jnd_patch.apply(vla, estimator, policy=policy, ratio=0.5, ranker="vla_pruner", pruner_window=2,
                         pruner_decay=0.5) as handle:
        per_step = []
        for pv in episode[:4]:
            vla.predict_action_tokens(ids, pv)
            per_step.append(_eager_action_rows(eager_vla, ids, pv, layers))
        assert len(handle.state.action_history) == 2  # steps 1 and 2 closed at step 3's prefill, window 2
        assert "vla_pruner" not in handle.last_step.note
    assert len(spy) == 3  # steps 1..3 compressed (step 0 has no previous step)
    last = spy[-1]
    assert torch.allclose(last.prefill_row, per_step[3][0], atol=1e-6)
    # steps 1 and 2 ran compressed: the eager model without compression is no reference for their
    # rows; step 0's rows are, and they open the history of step 1
    assert torch.allclose(spy[0].action_guide, per_step[0][1], atol=1e-6)
    assert torch.allclose(last.action_guide, temporal_guide(handle.state.action_history, 0.5).to(last.action_guide))


def test_history_is_reset_and_only_kept_for_this_ranker(vla, ids, episode, estimator):
    with jnd_patch.apply(vla, estimator, policy="strict_guarded", ratio=0.5, ranker="vla_pruner") as handle:
        for pv in episode:
            vla.predict_action_tokens(ids, pv)
        assert len(handle.state.action_history) == 3  # the default window of the public code
        handle.reset()
        assert handle.state.action_history == [] and handle.state.decode is None
        vla.predict_action_tokens(ids, episode[0])
        assert handle.last_step.relative_flops == 1.0
    with jnd_patch.apply(vla, estimator, policy="strict_guarded", ratio=0.5, ranker="fastv") as handle:
        for pv in episode[:3]:
            vla.predict_action_tokens(ids, pv)
        assert handle.state.action_history == [] and handle.state.action_count == 0  # nothing recorded for fastv


def test_vla_pruner_leaves_the_entropy_schedule_as_the_other_rankers_have_it(vla, ids, episode, estimator):
    """The plugin runs layers 0..K-1 for the action rows; the schedule must still read the same layers
    as every other ranker's (from the first controlled layer K, the protection layer being deeper).
    Catches recording entropy from layer 0 or from K - 1 (a longer, differently normalised schedule).
    Layers 6, 9, 11 scale to 2, 3, 4: K - 1 = 1, layer 0 is run for vla_pruner's action rows only."""
    got = {}
    for ranker in ("random", "fastv", "vla_pruner"):
        with jnd_patch.apply(vla, estimator, policy="strict_guarded", ratio=0.5, ranker=ranker,
                             layers=(6, 9, 11)) as handle:
            vla.predict_action_tokens(ids, episode[0])
            got[ranker] = handle.state.prev_entropy
            assert handle.state.action_count == (7 * 2 if ranker == "vla_pruner" else 0)  # layers 0 and 1
    assert got["random"].numel() == 12 - 2
    assert torch.equal(got["random"], got["fastv"]) and torch.equal(got["fastv"], got["vla_pruner"])


def test_prune_first_step_falls_back_to_the_semantic_level(vla, ids, episode, estimator):
    with jnd_patch.apply(vla, estimator, policy="budgeted", ratio=0.5, ranker="vla_pruner",
                         prune_first_step=True) as handle:
        vla.predict_action_tokens(ids, episode[0])
        step = handle.last_step
    assert step.pruned == 128
    assert "vla_pruner: no action-to-vision attention of earlier steps yet" in step.note


def test_reuse_decode_steps_under_vla_pruner_still_equal_the_unpatched_model(vla, ids, episode, estimator, vanilla,
                                                                          frames):
    """The decode steps after a reuse prefill run the plugin's path (to record action rows): same tokens."""
    with jnd_patch.apply(vla, estimator, policy="strict_guarded", ratio=0.6, ranker="vla_pruner") as handle:
        for _ in range(3):
            tok, log = vla.predict_action_tokens(ids, frames[2])
        assert max(handle.last_step.reused.values()) == round(0.6 * 256)
    assert torch.equal(tok, vanilla[2][0]) and torch.allclose(log, vanilla[2][1], atol=ATOL)


@pytest.mark.parametrize("options, message", [
    ({"pruner_window": 0}, r"pruner_window must be in 1..inf, got 0"),
    ({"pruner_window": 2.0}, r"pruner_window must be an integer, got 2.0 \(float\)"),
    ({"pruner_decay": 1.5}, r"pruner_decay must be in \[0, 1\], got 1.5"),
    ({"pruner_decay": float("nan")}, r"pruner_decay must be in \[0, 1\], got nan"),
])
def test_pruner_options_are_checked(options, message):
    with pytest.raises(SettingsError, match=message):
        jnd_patch.PatchSettings(ranker="vla_pruner", **options)
