import math

import pytest
import torch

import jnd_patch
from jnd_patch import selection as sel
from jnd_patch.errors import JNDPatchError
from jnd_patch.rankers import (
    RANKERS,
    Ranker,
    RankInputs,
    check_ranker,
    cosine_distance,
    divprune_order,
    max_min_diversity,
    order_to_scores,
    rank,
    sparsevlm_raters,
)

N = 256  # the estimator fixture's grid (16 x 16, one view)


def _inputs(n: int = N, estimator=None, seed: int = 0, **extra) -> RankInputs:
    g = torch.Generator().manual_seed(seed)
    return RankInputs(
        features=torch.randn(n, 64, generator=g),
        similarity=torch.rand(n, generator=g),
        estimator=estimator,
        score_kind="rel",
        generator=torch.Generator().manual_seed(seed),
        **extra,
    )


def _attention(n: int, t: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    # rows over the full sequence, restricted to the visual keys: each row's visual mass differs
    rows = torch.randn(t, n, generator=g).softmax(dim=1) * torch.rand(t, 1, generator=g)
    return rows[-1].clone(), rows


def _full_order(scores: torch.Tensor) -> list[int]:
    return sel.top_indices(scores, scores.numel()).tolist()


def _points_at_angles(degrees: list[float]) -> torch.Tensor:
    """2-D unit vectors; their 1 - cosine distance is monotone in the angle between them."""
    rad = torch.tensor(degrees, dtype=torch.float64) * math.pi / 180
    return torch.stack([rad.cos(), rad.sin()], dim=1).float()


# --- FastV -------------------------------------------------------------------------------------


def test_fastv_compresses_least_attended_first():
    row = torch.tensor([0.1, 0.5, 0.05, 0.3, 0.05])
    x = _inputs(5, last_row=row)
    scores = rank("fastv", x)
    assert _full_order(scores) == [2, 4, 0, 3, 1]  # tie 2/4 goes to the lower index
    assert x.notes == []
    # keep-the-top-2 rule of FastV: compressing 3 leaves exactly the two most attended
    assert set(_full_order(scores)[3:]) == {1, 3}


def test_fastv_fallback_is_random_and_noted():
    a, b = _inputs(32), _inputs(32)
    sa, sb = rank("fastv", a), rank("fastv", b)
    assert torch.equal(sa, sb)  # same generator seed, same order
    assert sorted(_full_order(sa)) == list(range(32))
    assert len(a.notes) == 1 and "fastv" in a.notes[0] and "random" in a.notes[0]


# --- SparseVLM ---------------------------------------------------------------------------------


def test_sparsevlm_rater_selection_and_order():
    # rows 0 and 2 look at the image (mean 0.25), rows 1 and 3 hardly do (mean 0.025)
    rows = torch.tensor(
        [
            [0.70, 0.20, 0.06, 0.04],
            [0.00, 0.00, 0.00, 0.10],
            [0.50, 0.40, 0.06, 0.04],
            [0.00, 0.00, 0.00, 0.10],
        ]
    )
    assert sparsevlm_raters(rows).tolist() == [0, 2]
    x = _inputs(4, text_rows=rows)
    order = _full_order(rank("sparsevlm", x))
    # raters' mean attention: [0.60, 0.30, 0.06, 0.04] -> least attended first
    assert order == [3, 2, 1, 0]
    # all four rows (non-raters look at token 3) would compress token 2 first: the raters matter
    assert _full_order(-rows.mean(0)) == [2, 3, 1, 0]
    assert x.notes == []


def test_sparsevlm_fallbacks_are_noted():
    x = _inputs(8)
    assert rank("sparsevlm", x).shape == (8,)
    assert len(x.notes) == 1 and "sparsevlm" in x.notes[0]
    flat = torch.full((3, 8), 0.125)
    flat[0, 0] = flat[1, 1] = flat[2, 2] = 0.5  # same mean per row: no row above the mean
    y = _inputs(8, text_rows=flat)
    order = _full_order(rank("sparsevlm", y))
    assert "all text rows" in y.notes[0]
    assert set(order[-3:]) == {0, 1, 2}  # each attended by one rater, all kept longest


# --- DivPrune ----------------------------------------------------------------------------------


def test_max_min_diversity_traced_by_hand():
    # angles 0, 20, 50, 120, 200 degrees; nearest-neighbour gaps 20, 20, 30, 70, 80 -> 200 first;
    # then farthest from {200}: 20 (180 deg); then 120 (80 deg); then 50 (30 deg); then 0.
    d = cosine_distance(_points_at_angles([0, 20, 50, 120, 200]))
    assert max_min_diversity(d, 5).tolist() == [4, 1, 3, 2, 0]
    assert max_min_diversity(d, 3).tolist() == [4, 1, 3]  # greedy: a prefix of the longer run
    assert max_min_diversity(d, 0).numel() == 0
    # budget 2 -> keep {4, 1, 3}; compress 0 (20 deg from kept) before 2 (30 deg), then kept reversed
    assert divprune_order(_points_at_angles([0, 20, 50, 120, 200]), 2).tolist() == [0, 2, 3, 1, 4]


def test_divprune_keeps_one_token_per_cluster():
    g = torch.Generator().manual_seed(3)
    centres = torch.eye(8)[:4] * 10
    feats = torch.cat([c + 0.05 * torch.randn(6, 8, generator=g) for c in centres])  # 4 clusters x 6
    cluster = torch.arange(24) // 6
    x = _inputs(24, budget=20)
    x.features = feats
    order = _full_order(rank("divprune", x))
    kept = order[20:]
    assert sorted(cluster[kept].tolist()) == [0, 1, 2, 3]  # the known max-min set: one per cluster
    assert x.notes == []


def test_divprune_greedy_step_is_max_min_on_random_points():
    feats = torch.randn(40, 16, generator=torch.Generator().manual_seed(5))
    d = cosine_distance(feats)
    picks = max_min_diversity(d, 12).tolist()
    assert len(set(picks)) == 12
    nearest = d.masked_fill(torch.eye(40, dtype=torch.bool), float("inf")).min(0).values
    assert picks[0] == int(nearest.argmax())
    for i in range(1, 12):
        rest = [j for j in range(40) if j not in picks[:i]]
        gaps = d[picks[:i]][:, rest].min(0).values
        assert math.isclose(float(d[picks[:i], picks[i]].min()), float(gaps.max()), rel_tol=1e-6)


def test_divprune_unselected_are_the_compressed_and_ordered_by_redundancy():
    feats = torch.randn(30, 8, generator=torch.Generator().manual_seed(7))
    order = divprune_order(feats, 18)
    keep = max_min_diversity(cosine_distance(feats), 12)
    assert set(order[18:].tolist()) == set(keep.tolist())
    assert order[18:].tolist() == keep.flip(0).tolist()
    d = cosine_distance(feats)[keep][:, order[:18]].min(0).values
    assert torch.all(d[1:] >= d[:-1])  # most redundant (closest to the kept set) first


def test_divprune_edge_budgets_and_fallback():
    feats = torch.randn(10, 4, generator=torch.Generator().manual_seed(1))
    full = max_min_diversity(cosine_distance(feats), 10)
    assert divprune_order(feats, 10).tolist() == full.flip(0).tolist()
    assert divprune_order(feats, 0).tolist() == full.flip(0).tolist()
    x = _inputs(10)
    x.features = feats
    assert _full_order(rank("divprune", x)) == full.flip(0).tolist()
    assert "divprune" in x.notes[0] and "budget" in x.notes[0]
    with pytest.raises(JNDPatchError, match="budget 11 outside"):
        rank("divprune", _inputs(10, budget=11))


def test_order_to_scores_round_trips():
    order = torch.randperm(50, generator=torch.Generator().manual_seed(2))
    assert _full_order(order_to_scores(order)) == order.tolist()


# --- input checks ------------------------------------------------------------------------------


def test_bad_attention_shapes_are_clear_errors():
    with pytest.raises(JNDPatchError, match=r"last_row must be \(8,\)"):
        rank("fastv", _inputs(8, last_row=torch.rand(7)))
    with pytest.raises(JNDPatchError, match=r"text_rows must be \(T, 8\)"):
        rank("sparsevlm", _inputs(8, text_rows=torch.rand(8)))
    with pytest.raises(JNDPatchError, match=r"text_rows must be \(T, 8\)"):
        rank("sparsevlm", _inputs(8, text_rows=torch.rand(0, 8)))
    with pytest.raises(JNDPatchError, match=r"prefill_row must be \(8,\)"):
        rank("vla_pruner", _inputs(8, budget=4, prefill_row=torch.rand(8, 1)))
    with pytest.raises(JNDPatchError, match=r"action_guide must be \(8,\)"):
        rank("vla_pruner", _inputs(8, budget=4, prefill_row=torch.rand(8), action_guide=torch.rand(9)))


def test_check_ranker_names():
    for name in ("fastv", "sparsevlm", "divprune", "random", "vla_cache", "vla_pruner"):
        check_ranker(name, None)
    with pytest.raises(JNDPatchError, match="needs an estimator"):
        check_ranker("jnd", None)
    with pytest.raises(JNDPatchError, match="unknown ranker"):
        check_ranker("fast_v", None)


# --- shared: every ranker under the shared budget / guard / candidate rules ----------------------


@pytest.fixture(params=sorted(RANKERS))
def ranked(request, estimator):
    last, rows = _attention(N, 12, seed=4)
    prefill, guide = _attention(N, 2, seed=6)[1]  # two more attention-like rows
    x = _inputs(N, estimator=estimator, seed=4, budget=round(0.6 * N), last_row=last, text_rows=rows,
                prefill_row=prefill, action_guide=guide)
    scores = rank(request.param, x)
    g = torch.Generator().manual_seed(9)
    candidates = torch.randperm(N, generator=g)[:100]
    return request.param, scores, candidates, x


def test_every_ranker_gives_finite_scores_without_notes(ranked):
    name, scores, _, x = ranked
    assert scores.shape == (N,) and scores.dtype.is_floating_point
    assert torch.isfinite(scores).all()
    assert x.notes == []  # all inputs given: no fallback


@pytest.mark.parametrize("ratio", [0.3, 0.6, 0.8, 0.9, 0.95])
def test_every_ranker_strict_guarded_exact_budget_never_guard(ranked, ratio):
    _, scores, candidates, x = ranked
    budget = round(ratio * N)
    guard = sel.top_indices(x.text_rows.mean(0), sel.guard_size(N, budget, 0.1))  # as the patch: text-row attention
    order, n_safe = sel.reuse_order(scores, candidates, budget, "strict_guarded", guard)
    assert order.numel() == budget and len(set(order.tolist())) == budget
    assert not set(order.tolist()) & set(guard.tolist())
    safe = set(sel.set_difference(candidates, guard).tolist())
    assert set(order[:n_safe].tolist()) <= safe  # candidates first ...
    assert n_safe == min(budget, len(safe))
    first = scores[order[:n_safe]]
    assert torch.all(first[1:] <= first[:-1])  # ... in the ranker's order


def test_every_ranker_soft_uses_candidates_only(ranked):
    _, scores, candidates, x = ranked
    order, n_safe = sel.reuse_order(scores, candidates, x.budget, "soft", candidates[:0])  # soft has no guard
    assert n_safe == order.numel() == min(x.budget, candidates.numel())
    assert set(order.tolist()) <= set(candidates.tolist())
    assert order.tolist() == sel.top_indices(scores, x.budget, among=candidates).tolist()


def test_every_ranker_budgeted_rule_is_prune_order(ranked):
    """Budgeted pruning (``prune_order``): exactly kappa, the TopK candidates by score first, then the
    best-scoring others; never a blocked position. Catches prune_order falling short (soft) or filling
    from anything but the score."""
    _, scores, candidates, _ = ranked
    blocked = torch.arange(240, 256)  # e.g. a view that is not compressed
    for kappa in (64, 128, 192, 224):
        pruned, n_safe = sel.prune_order(scores, candidates, kappa, blocked)
        assert pruned.numel() == kappa and len(set(pruned.tolist())) == kappa
        assert not set(pruned.tolist()) & set(blocked.tolist())
        safe = sel.set_difference(candidates, blocked)
        assert n_safe == min(kappa, safe.numel())
        assert pruned[:n_safe].tolist() == sel.top_indices(scores, n_safe, among=safe).tolist()
        rest = torch.ones(N, dtype=torch.bool)
        rest[pruned] = False
        rest[blocked] = False
        if n_safe < kappa:
            assert scores[pruned[n_safe:]].min() >= scores[rest].max()


@pytest.mark.parametrize("kind", ["rel", "abs"])
def test_the_jnd_ranker_is_the_estimators_score(estimator, kind):
    """Catches rel and abs swapped (they order the tokens differently)."""
    x = _inputs(N, estimator=estimator)
    x.score_kind = kind
    expected = estimator.scores(x.features[None], kind=kind)[0]
    assert torch.allclose(rank("jnd", x), expected)
    other = estimator.scores(x.features[None], kind="abs" if kind == "rel" else "rel")[0]
    assert _full_order(expected) != _full_order(other)


@pytest.mark.parametrize(("policy", "kind"), [("strict_guarded", "rel"), ("soft", "rel"), ("budgeted", "abs")])
def test_the_patch_ranks_by_its_paradigms_score(vla, ids, frames, estimator, policy, kind):
    """KV reuse ranks by the estimator's ``rel`` score, pruning by ``abs``, of the decoder's visual tokens."""
    with jnd_patch.apply(vla, estimator, policy=policy, ratio=0.5) as handle:
        vla.predict_action_tokens(ids, frames[0])
        vla.predict_action_tokens(ids, frames[0])
        step = handle.last_step
    with torch.no_grad():
        features = vla.embed(torch.cat([ids, torch.full_like(ids[:, :1], 29871)], dim=1), frames[0])[0, 1:257]
        expected = estimator.scores(features[None], kind=kind)[0]
    assert torch.allclose(step.scores, expected, atol=1e-6)


class _LastFirst(Ranker):
    """A user's own ranker: compress the highest indices first."""

    name = "last_first"

    def score(self, inputs: RankInputs) -> torch.Tensor:
        return torch.arange(inputs.features.shape[0], dtype=torch.float32)


def test_apply_takes_a_users_ranker_instance(vla, ids, frames):
    """No registration, no estimator: its scores decide the order; the report names it."""
    with jnd_patch.apply(vla, None, policy="budgeted", ratio=0.25, ranker=_LastFirst(),
                         prune_first_step=True) as handle:
        vla.predict_action_tokens(ids, frames[0])
        step = handle.last_step
    assert step.ranker == "last_first" and torch.equal(step.selected, torch.arange(255, 191, -1))
    assert "last_first" not in RANKERS
    with pytest.raises(JNDPatchError, match="ranker must be a str"):
        jnd_patch.apply(vla, None, ranker=object())


def test_ranker_scores_are_deterministic(ranked):
    name, scores, _, x = ranked
    again = RankInputs(**{**x.__dict__, "generator": torch.Generator().manual_seed(4), "notes": []})
    assert torch.equal(rank(name, again), scores)


def test_divprune_order_is_a_permutation_for_every_budget():
    feats = torch.randn(12, 6, generator=torch.Generator().manual_seed(8))
    for budget in range(13):
        assert sorted(divprune_order(feats, budget).tolist()) == list(range(12))
