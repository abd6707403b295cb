import math

import pytest
import torch

from jnd_patch import selection as sel


def test_patch_similarity_identical_and_changed():
    a = torch.rand(3, 224, 224)
    b = a.clone()
    b[:, :14, :14] = torch.rand(3, 14, 14)  # change grid cell (0, 0) only
    sim = sel.patch_similarity(a, b, 14)
    assert sim.shape == (256,)
    assert sim[0] < 0.99
    assert torch.allclose(sim[1:], torch.ones(255), atol=1e-6)
    # row-major order: cell (1, 0) is index 16
    c = a.clone()
    c[:, 14:28, :14] = 0
    assert sel.patch_similarity(a, c, 14).argmin() == 16


def test_stable_set_threshold_and_cap():
    sim = torch.tensor([0.999, 0.5, 0.997, 0.9999, 0.996, 0.1])
    assert sel.stable_set(sim, 0.996, 10).tolist() == [3, 0, 2, 4]
    assert sel.stable_set(sim, 0.996, 2).tolist() == [3, 0]
    assert sel.stable_set(sim, 1.1, 2).numel() == 0


def test_reuse_order_soft_takes_only_candidates():
    scores = torch.arange(10.0)
    cand = torch.tensor([1, 2, 3])
    order, n_safe = sel.reuse_order(scores, cand, 5, "soft", torch.tensor([], dtype=torch.long))
    assert order.tolist() == [3, 2, 1] and n_safe == 3
    order, _ = sel.reuse_order(scores, cand, 2, "soft", torch.tensor([], dtype=torch.long))
    assert order.tolist() == [3, 2]


def test_reuse_order_strict_exact_and_guarded():
    scores = torch.arange(10.0)
    cand = torch.tensor([1, 2])
    guard = torch.tensor([9, 8])
    order, n_safe = sel.reuse_order(scores, cand, 6, "strict_guarded", guard)
    assert n_safe == 2
    assert order.tolist() == [2, 1, 7, 6, 5, 4]  # candidates first, then fallback by score
    assert not set(order.tolist()) & {8, 9}


def test_empty_candidates():
    scores = torch.rand(16)
    empty = torch.tensor([], dtype=torch.long)
    order, n_safe = sel.reuse_order(scores, empty, 4, "soft", empty)
    assert order.numel() == 0 and n_safe == 0
    order, n_safe = sel.reuse_order(scores, empty, 4, "strict_guarded", empty)
    assert order.numel() == 4 and n_safe == 0


@pytest.mark.parametrize("ratio", [0.0, 0.3, 0.6, 0.8, 0.9, 0.95, 0.99])
def test_guard_rule_keeps_budget_feasible(ratio):
    n = 256
    budget = round(ratio * n)
    g = sel.guard_size(n, budget, 0.1)
    assert g + budget <= n
    if ratio <= 0.9:
        assert g == 25
    scores = torch.rand(n)
    guard = sel.top_indices(torch.rand(n), g)
    order, _ = sel.reuse_order(scores, torch.arange(0, n, 7), budget, "strict_guarded", guard)
    assert order.numel() == budget and not torch.isin(order, guard).any()


def test_layer_budgets():
    assert sel.layer_budgets(0.5, 100, [0.2, 0.1, 0.6, 1.0]) == [10, 10, 30, 50]
    assert sel.layer_budgets(0.6, 256, [1.0, 1.0]) == [154, 154]
    assert sel.layer_budgets(0.0, 256, [0.5, 1.0]) == [0, 0]


def test_entropy_schedule():
    # lower entropy -> more reuse; increases damped, never decreasing over controlled layers
    e = torch.tensor([3.0, 2.0, 1.0, 2.5])
    w = sel.entropy_schedule(e, [1, 2, 3], growth=0.5)
    # reuse = 1 - norm = [0, .5, 1, .25]; damped: [0, .25, .625, .25]; cummax over [1,2,3]
    assert w == pytest.approx([0.25 / 0.625, 1.0, 1.0])
    assert sel.entropy_schedule(torch.ones(4), [1, 2], 0.55) == [1.0, 1.0]


def test_attention_probs_causal():
    q = torch.randn(2, 3, 8)
    k = torch.randn(2, 5, 8)
    pos = torch.tensor([0, 2, 4])
    p = sel.attention_probs(q, k, sel.causal_bias(pos, 5))
    assert torch.allclose(p.sum(-1), torch.ones(2, 3))
    assert p[:, 0, 1:].abs().max() == 0 and p[:, 1, 3:].abs().max() == 0
    assert p[:, 2].min() > 0
    # the rows a query may see are softmax(q k^T / sqrt(hd)) over exactly those keys; the module's scale wins
    for scale, factor in ((None, 8 ** -0.5), (0.3, 0.3)):
        p = sel.attention_probs(q, k, sel.causal_bias(pos, 5), scale)
        for row, last in enumerate(pos.tolist()):
            expect = (q[:, row : row + 1] @ k[:, : last + 1].transpose(-1, -2) * factor).softmax(-1)[:, 0]
            assert torch.allclose(p[:, row, : last + 1], expect, atol=1e-6)
    assert torch.allclose(sel.attention_probs(q, k, None), (q @ k.transpose(-1, -2) / 8 ** 0.5).softmax(-1),
                          atol=1e-6)


def test_mean_entropy_counts_masked_keys_as_zero():
    probs = torch.tensor([[[0.5, 0.5, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]]])  # (H=1, t=2, L=4)
    assert float(sel.mean_entropy(probs)) == pytest.approx(math.log(2) / 2)
    uniform = torch.full((3, 2, 8), 1 / 8)
    assert float(sel.mean_entropy(uniform)) == pytest.approx(math.log(8))


def test_prune_order_is_eq_12():
    scores = torch.tensor([0.9, 0.1, 0.8, 0.7, 0.3, 0.6, 0.2, 0.5])
    candidates = torch.tensor([1, 3, 5, 6])
    blocked = torch.tensor([0])
    # |C| >= kappa: TopK of the candidates by score only
    order, n_safe = sel.prune_order(scores, candidates, 2, blocked)
    assert order.tolist() == [3, 5] and n_safe == 2
    # |C| < kappa: all candidates (by score), then the best-scoring others, never a blocked one
    order, n_safe = sel.prune_order(scores, candidates, 6, blocked)
    assert order.tolist() == [3, 5, 6, 1, 2, 7] and n_safe == 4
    with pytest.raises(ValueError, match="cannot reach budget"):
        sel.prune_order(scores, candidates, 8, blocked)


def test_per_view_prune_order_splits_the_budget_between_the_views():
    """Two views of 4: the scores favour view 1, so one joint ranking prunes all of it and keeps view 0
    whole; the per-view order prunes 2 of each (an odd budget: the first view takes the extra one)."""
    scores = torch.tensor([0.1, 0.2, 0.3, 0.4, 0.9, 0.8, 0.7, 0.6])
    candidates, blocked = torch.arange(8), torch.tensor([], dtype=torch.long)
    views = [torch.arange(0, 4), torch.arange(4, 8)]
    joint, _ = sel.prune_order(scores, candidates, 4, blocked)
    assert sorted(joint.tolist()) == [4, 5, 6, 7]
    order, n_safe = sel.per_view_prune_order(scores, candidates, 4, blocked, views)
    assert order.tolist() == [3, 2, 4, 5] and n_safe == 4
    order, _ = sel.per_view_prune_order(scores, candidates, 3, blocked, views)
    assert order.tolist() == [3, 2, 4]
    # within a view: candidates first, then the best others of that view, never a blocked one
    order, n_safe = sel.per_view_prune_order(scores, torch.tensor([0, 6]), 4, torch.tensor([3]), views)
    assert order.tolist() == [0, 2, 6, 4] and n_safe == 2


def test_mean_attention_is_the_row_mean_of_the_full_map_in_any_chunking():
    # catches: a mean over heads only, a dropped last chunk, chunks that forget their own positions (causal)
    g = torch.Generator().manual_seed(0)
    q, k = torch.randn(2, 7, 4, generator=g), torch.randn(2, 7, 4, generator=g)
    pos = torch.arange(7)
    full = sel.attention_probs(q, k, sel.causal_bias(pos, 7)).mean(dim=(0, 1))
    for chunk in (1, 3, 7, 100):
        assert torch.allclose(sel.mean_attention(q, k, pos, causal=True, chunk=chunk), full, atol=1e-6)
    assert float(sel.mean_attention(q, k, pos, causal=False).sum()) == pytest.approx(1.0)
    assert sel.mean_attention(q, k, pos, causal=True)[0] > full.new_tensor(1 / 7)  # every row sees key 0
