"""``policy="jnd_threshold"``: the threshold math on hand-built features, the policy through the patch
(exactness, guard, cap, reports, both families, compress_views), its settings, and its table cells."""

import numpy as np
import pytest
import torch
from reference import eager_prefill, text_to_vision

import jnd_patch
from jnd_patch import EstimatorConfig, JNDEstimator, SettingsError
from jnd_patch import selection as sel
from jnd_patch.families.architectures import SmallOFT
from jnd_patch.libero import tables
from jnd_patch.testing import moving_object_frames, prompt_ids, random_pixel_values, random_proprio

ATOL = 1e-5


def vla_text_positions(out) -> torch.Tensor:
    """SmallOpenVLA's text queries: every position after the visual block."""
    return torch.arange(257, out.attentions[0].shape[-1])
EMPTY = torch.tensor([], dtype=torch.long)


# --- the threshold math ----------------------------------------------------------------------------


def _hand_built() -> tuple[torch.Tensor, torch.Tensor]:
    """Four tokens whose change is exactly 5, 5, 5 and 0 (a 3-4-5 step is exact in float)."""
    prev = torch.zeros(4, 2)
    cur = torch.tensor([[3.0, 4.0], [3.0, 4.0], [3.0, 4.0], [0.0, 0.0]])
    return sel.feature_change(cur, prev), torch.tensor([5.0, 6.0, 4.0, 2.0])  # at, inside, above, unchanged


def test_a_token_at_its_tolerance_is_reused_above_is_not():
    # catches: a strict "<" (drops token 0), ignoring the tolerance, comparing against rel scores
    change, tol = _hand_built()
    assert change.tolist() == [5.0, 5.0, 5.0, 0.0]
    order, n_below = sel.threshold_order(change, tol, 1.0, EMPTY)
    assert n_below == 3
    assert order.tolist() == [3, 1, 0]  # furthest inside first: unchanged, then 1 - 5/6, then exactly at
    assert sel.jnd_slack(change, tol, 1.0).tolist() == pytest.approx([0.0, 1 / 6, -0.25, 1.0])


def test_margin_scales_the_tolerance():
    # catches: margin ignored or applied to the change instead of the tolerance
    change, tol = _hand_built()
    assert sel.threshold_order(change, tol, 2.0, EMPTY)[1] == 4  # 5 <= 2 * 4
    assert sel.threshold_order(change, tol, 0.5, EMPTY)[0].tolist() == [3]  # 5 > 0.5 * 6
    assert sel.threshold_order(change[:1], torch.tensor([10.0]), 0.5, EMPTY)[0].tolist() == [0]  # exactly at
    with pytest.raises(ValueError, match="margin must be a finite number > 0"):
        sel.threshold_order(change, tol, 0.0, EMPTY)


def test_a_large_margin_keeps_the_order_of_change_over_tolerance():
    # catches: the slack computed in float32, where 1 - c / (a*T) rounds neighbours into ties at a
    # cap-only margin and the cap then cuts by index
    g = torch.Generator().manual_seed(0)
    change, tol = torch.rand(256, generator=g) + 0.5, torch.rand(256, generator=g) + 0.5
    expected = torch.argsort(change / tol)[:100].tolist()
    for margin in (100.0, 1e6):
        order, n_below = sel.threshold_order(change, tol, margin, EMPTY, cap=100)
        assert n_below == 256 and order.tolist() == expected


def test_no_tolerance_means_reused_only_if_unchanged():
    change, tol = torch.tensor([0.0, 1e-6]), torch.zeros(2)
    assert sel.threshold_order(change, tol, 1.0, EMPTY)[0].tolist() == [0]
    assert sel.jnd_slack(change, tol, 1.0).tolist() == [0.0, -1.0]  # clamped: finite for heatmaps


def test_guard_is_never_reused_and_cap_keeps_the_safest():
    # catches: guard ignored; a cap cutting by index instead of by slack; the count taken after the guard
    change, tol = _hand_built()
    order, n_below = sel.threshold_order(change, tol, 1.0, torch.tensor([3, 1]))
    assert order.tolist() == [0] and n_below == 3
    assert sel.threshold_order(change, tol, 1.0, EMPTY, cap=2)[0].tolist() == [3, 1]
    assert sel.threshold_order(change, tol, 1.0, EMPTY, cap=0)[0].numel() == 0


def test_layer_counts_nested_and_exact_at_the_deepest():
    assert sel.layer_counts(50, [0.2, 0.1, 0.6, 1.0]) == [10, 10, 30, 50]
    assert sel.layer_counts(0, [0.5, 1.0]) == [0, 0]
    assert sel.layer_counts(7, [1.0]) == [7]


# --- through the patch (tiny OpenVLA) ----------------------------------------------------------------


def _visual_features(vla, ids, pv) -> torch.Tensor:
    full = torch.cat([ids, torch.full_like(ids[:, :1], 29871)], dim=1)
    with torch.no_grad():
        return vla.embed(full, pv)[0, 1:257]


@pytest.mark.parametrize(("ratio", "guard_fraction", "expected"), [(1.0, 0.1, 256 - 25), (0.6, 0.1, 154),
                                                                     (1.0, 0.0, 256)])
def test_unchanged_frame_reuses_all_but_the_guard_and_equals_unpatched(vla, eager_vla, ids, frames, vanilla, estimator,
                                                                      ratio, guard_fraction, expected):
    """Every token is within tolerance (change 0): reused = N - guard (or the cap); output = unpatched.
    The guard: the top of the unpatched eager model's text-to-vision attention (layer 15 -> 6 of 12)."""
    out = eager_prefill(eager_vla, ids, frames[0])
    prev_attention = text_to_vision(out, 6, vla_text_positions(out))
    with jnd_patch.apply(vla, estimator, policy="jnd_threshold", ratio=ratio, guard_fraction=guard_fraction) as handle:
        tok, log = vla.predict_action_tokens(ids, frames[0])
        assert "no previous step" in handle.last_step.note and handle.last_step.achieved_ratio == 0.0
        for _ in range(2):  # the same frame: the reused step's attention is the unpatched one again
            tok, log = vla.predict_action_tokens(ids, frames[0])
            step = handle.last_step
            assert step.candidates == 256 and step.fallback == 0
            assert max(step.reused.values()) == step.selected.numel() == expected
            assert step.achieved_ratio == pytest.approx(expected / 256)
            counts = [step.reused[i] for i in sorted(step.reused)]
            assert counts == sorted(counts)  # the schedule's sets are nested
            guard = sel.top_indices(prev_attention, int(guard_fraction * 256))
            assert torch.equal(step.guard, guard) and not torch.isin(step.selected, guard).any()
            assert step.relative_flops < 1.0
            assert torch.equal(tok, vanilla[0][0]) and torch.allclose(log, vanilla[0][1], atol=ATOL)


def test_tiny_margin_and_a_changed_frame_reuse_nothing(vla, ids, frames, vanilla, estimator):
    # catches: a selection that falls back to a budget (or to the stable set) when nothing is within tolerance
    with jnd_patch.apply(vla, estimator, policy="jnd_threshold", ratio=1.0, margin=1e-9) as handle:
        vla.predict_action_tokens(ids, frames[0])
        tok, log = vla.predict_action_tokens(ids, frames[1])
        step = handle.last_step
    assert step.candidates == 0 and sum(step.reused.values()) == 0 and step.achieved_ratio == 0.0
    assert step.relative_flops == 1.0
    assert torch.equal(tok, vanilla[1][0]) and torch.allclose(log, vanilla[1][1], atol=ATOL)


def test_reused_set_is_exactly_the_tokens_within_tolerance_minus_the_guard(vla, eager_vla, ids, estimator):
    """Independent check on a moving object: change of the projected tokens vs alpha * ||G(f)||.
    Catches: rel instead of abs score, features of the wrong step, a guard from the wrong attention."""
    episode = moving_object_frames(4, seed=3, speed=10)
    margin = 0.3
    with jnd_patch.apply(vla, estimator, policy="jnd_threshold", ratio=1.0, margin=margin) as handle:
        for prev_pv, pv in zip(episode[:-1], episode[1:], strict=True):
            handle.reset()  # a full previous step: its attention is the unpatched model's
            vla.predict_action_tokens(ids, prev_pv)
            vla.predict_action_tokens(ids, pv)
            out = eager_prefill(eager_vla, ids, prev_pv)
            prev_attention = text_to_vision(out, 6, vla_text_positions(out))
            step = handle.last_step
            cur, prev = _visual_features(vla, ids, pv), _visual_features(vla, ids, prev_pv)
            change = (cur - prev).norm(dim=-1)
            with torch.no_grad():
                tolerance = estimator.scores(cur[None], kind="abs")[0]
            inside = change <= margin * tolerance
            guard = sel.top_indices(prev_attention, 25)
            expected = inside.clone()
            expected[guard] = False
            assert 0 < int(expected.sum()) < 256 - 25  # the frame pair really splits the tokens
            assert step.candidates == int(inside.sum())
            assert sorted(step.selected.tolist()) == torch.nonzero(expected).flatten().tolist()
            assert torch.equal(step.scores >= 0, inside)


def test_ratio_zero_is_the_original_model(vla, ids, frames, vanilla, estimator):
    with jnd_patch.apply(vla, estimator, policy="jnd_threshold", ratio=0.0) as handle:
        for pv, (tok0, log0) in zip(frames[:2], vanilla[:2], strict=True):
            tok, log = vla.predict_action_tokens(ids, pv)
            assert torch.equal(tok, tok0) and torch.equal(log, log0)
            assert handle.last_step.note == "ratio 0: original forward"


def test_reset_forgets_the_previous_features(vla, ids, frames, vanilla, estimator):
    with jnd_patch.apply(vla, estimator, policy="jnd_threshold", ratio=1.0) as handle:
        vla.predict_action_tokens(ids, frames[0])
        assert handle.state.prev_features.shape == (256, 64)
        handle.reset()
        assert handle.state.prev_features is None
        tok, log = vla.predict_action_tokens(ids, frames[1])
        assert handle.last_step.relative_flops == 1.0 and sum(handle.last_step.reused.values()) == 0
    assert torch.allclose(log, vanilla[1][1], atol=ATOL)


# --- OpenVLA-OFT and compress_views ----------------------------------------------------------------


@pytest.mark.parametrize("views", [None, (0,)])
def test_oft_unchanged_frame_equals_unpatched(views):
    oft = SmallOFT(seed=0)
    torch.manual_seed(2)
    est = JNDEstimator(EstimatorConfig(dim=64, views=2 if views is None else 1, reduction=8,
                                       backbone="openvla_oft")).eval()
    ids, pv, proprio = prompt_ids(12, seed=1), random_pixel_values(0, views=2), random_proprio(0)
    with torch.no_grad():
        ref = oft(ids, pv, proprio)
        with jnd_patch.apply(oft, est, policy="jnd_threshold", ratio=1.0, compress_views=views) as handle:
            oft(ids, pv, proprio)
            out = oft(ids, pv, proprio)
            step = handle.last_step
    n = 512 if views is None else 256
    assert step.compressible == n and step.candidates == n
    assert step.selected.numel() == n - int(0.1 * n)
    assert bool((step.selected < n).all())  # views=(0,): the wrist view is never reused; never the proprio token
    assert torch.allclose(out.actions, ref.actions, atol=ATOL)
    assert torch.allclose(out.last_hidden_state, ref.last_hidden_state, atol=ATOL)


# --- settings ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("options, message", [
    ({"margin": 0.0}, r"margin must be a finite number > 0 or inf, got 0.0 \(alpha"),
    ({"margin": -1.0}, r"margin must be a finite number > 0 or inf, got -1.0"),
    ({"margin": float("nan")}, r"margin must be a finite number > 0 or inf, got nan"),
    ({"margin": float("-inf")}, r"margin must be a finite number > 0 or inf, got -inf"),
    ({"margin": "1"}, r"margin must be a real number, got '1' \(str\)"),
    ({"margin": True}, r"margin must be a real number, got True \(bool\)"),
    ({"ratio": 1.5}, r"ratio must be in \[0, 1\], got 1.5 \(jnd_threshold: the most visual tokens reused; 1 = no"),
    ({"ranker": "fastv"}, r"ranker 'fastv' has no role under policy 'jnd_threshold'"),
])
def test_threshold_settings_that_mean_nothing_are_refused(options, message):
    with pytest.raises(SettingsError, match=message):
        jnd_patch.PatchSettings(policy="jnd_threshold", **options)


def test_margin_belongs_to_jnd_threshold_and_numbers_of_any_kind_work():
    with pytest.raises(SettingsError, match="margin is read by policy 'jnd_threshold', not by policy 'strict_guarded'"):
        jnd_patch.PatchSettings(policy="strict_guarded", margin=0.5)
    with pytest.raises(SettingsError, match=r"ratio must be in \[0, 1\)"):  # a cap of 1 is this policy's only
        jnd_patch.PatchSettings(policy="strict_guarded", ratio=1.0)
    s = jnd_patch.PatchSettings(policy="jnd_threshold", ratio=np.float32(1.0), margin=np.float64(0.5))
    assert type(s.options.margin) is float and s.options.margin == 0.5 and s.ratio == 1.0
    assert jnd_patch.PatchSettings(policy="jnd_threshold", margin=torch.tensor(2)).options.margin == 2.0


def test_jnd_threshold_needs_an_estimator(vla):
    with pytest.raises(SettingsError, match="policy 'jnd_threshold' needs an estimator"):
        jnd_patch.apply(vla, None, policy="jnd_threshold")
    assert "forward" not in vla.language_model.model.layers[0].__dict__  # nothing was installed


# --- rollout tables -----------------------------------------------------------------------------------


def _record(policy, ratio, ranker, achieved):
    return {"key": f"{policy}{ratio}{ranker}{achieved}", "model": "tiny", "family": "openvla",
            "random_weights": True, "policy": policy, "ratio": ratio, "ranker": ranker, "suite": "libero_spatial",
            "task_id": 0, "trial": 0,
            "success": True, "error": None, "latency_ms": [10.0] * len(achieved), "flops": [1e12] * len(achieved),
            "relative_flops": [0.5] * len(achieved), "achieved": achieved, "chunk": 1, "timing": "wall_clock",
            "device": "cpu", "max_steps": None}


def test_tables_show_the_spread_of_the_achieved_ratio_for_jnd_threshold():
    # catches: the spread missing, the population instead of the sample sd, a cap labelled as a ratio
    recs = [_record("strict_guarded", 0.6, "jnd", [0.0, 0.6, 0.6]),
            _record("jnd_threshold", 1.0, "jnd", [0.0, 0.5, 0.7]),
            _record("jnd_threshold", 0.6, "jnd", [0.0, 0.6])]
    rows = {(r["policy"], r["ratio"]): r for r in tables.summarize(recs)}
    thr = rows[("jnd_threshold", 1.0)]
    assert thr["achieved_ratio"] == pytest.approx(0.4)
    assert thr["achieved_sd"] == pytest.approx(float(np.std([0.0, 0.5, 0.7], ddof=1)))
    text = tables.markdown(tables.summarize(recs))
    assert "*JND-threshold KV reuse (jnd_threshold), no cap*" in text
    assert "*JND-threshold KV reuse (jnd_threshold), cap = 60%*" in text
    assert "*KV cache reuse (strict_guarded), ratio = 60%*" in text
    lines = [line.split(" | ") for line in text.splitlines() if line.startswith("| jnd ")]
    header = next(line for line in text.splitlines() if line.startswith("| Method")).split(" | ")
    col = header.index("Achieved ratio(%)")
    assert [line[col] for line in lines] == ["40.0", "30.0 ± 42.4", "40.0 ± 36.1"]  # strict_guarded: mean only
