"""Exactness of every (model, policy, ranker, options) case of ``cases.CASES`` against the unpatched model.

KV reuse with an unchanged frame must give the unpatched outputs (stale K/V == fresh K/V);
budgeted pruning must give the eager model with the pruned keys hidden (``reference.hide_keys``);
ratio 0 and ``handle.disabled()`` must give the unpatched outputs bit for bit.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import pytest
import torch
from cases import CASES, Case
from reference import hide_keys

import jnd_patch

ATOL = 1e-5
BASE = [c for c in CASES if c.ratio == 0.6 and not c.options]
# ratio 0 runs the original forward whatever the ranker: one per (model, paradigm)
PER_PARADIGM = [c for c in BASE if c.ranker == "jnd"]
# the three paths a step can take: selected before the forward, at layer K (attention rankers), and
# with decode steps run by the plugin (action-row rankers)
PER_PATH = [c for c in BASE if c.ranker in ("jnd", "fastv", "vla_pruner")]


@dataclass
class Bench:
    """One tiny model with what the tests need: a step per frame, its unpatched outputs, its masked reference."""

    model: torch.nn.Module
    eager: torch.nn.Module
    estimators: dict[int, jnd_patch.JNDEstimator]  # by views scored
    step: Callable[[int], Any]  # frame index -> comparable outputs (a tuple of tensors)
    masked: Callable[[int, torch.Tensor, int], Any]  # frame, pruned indices, cut layer -> reference outputs
    vanilla: list[Any]

    def estimator(self, case: Case) -> jnd_patch.JNDEstimator:
        views = case.options.get("compress_views")
        return self.estimators[len(views) if views is not None else max(self.estimators)]


def _close(out: tuple, ref: tuple) -> None:
    for got, want in zip(out, ref, strict=True):
        if got.is_floating_point():
            assert torch.allclose(got, want, atol=ATOL), float((got - want).abs().max())
        else:
            assert torch.equal(got, want)


def _equal(out: tuple, ref: tuple) -> None:
    assert all(torch.equal(got, want) for got, want in zip(out, ref, strict=True))


@pytest.fixture(scope="module")
def benches(vla, eager_vla, estimator, ids, frames, vanilla, oft_model, eager_oft, oft_estimators, oft_inputs):
    def openvla_masked(f: int, pruned: torch.Tensor, cut: int):
        with hide_keys(eager_vla.language_model.model, pruned, cut, start=1, causal=True):
            return eager_vla.predict_action_tokens(ids, frames[f])

    oft_ids, oft_frames, proprio = oft_inputs

    def oft_step(f: int, model: torch.nn.Module = oft_model) -> tuple:
        with torch.no_grad():
            out = model(oft_ids, oft_frames[f], proprio)
        return out.actions, out.last_hidden_state

    def oft_masked(f: int, pruned: torch.Tensor, cut: int):
        with hide_keys(eager_oft.language_model.model, pruned, cut, start=1, causal=False):
            return list(oft_step(f, eager_oft))

    return {
        "openvla": Bench(vla, eager_vla, {1: estimator}, lambda f: vla.predict_action_tokens(ids, frames[f]),
                         openvla_masked, vanilla),
        "oft": Bench(oft_model, eager_oft, oft_estimators, oft_step, oft_masked, [oft_step(0), oft_step(1)]),
    }


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.id)
def test_unchanged_frame_is_exact(benches, case):
    """Reuse: the unpatched outputs; pruning: the masked reference. Prefill and (OpenVLA) all decode steps."""
    bench = benches[case.model]
    with jnd_patch.apply(bench.model, bench.estimator(case), **case.apply_kwargs()) as handle:
        bench.step(0)  # full step, records what the next one reads
        out = bench.step(0)
        step, cut = handle.last_step, handle.paradigm.resolved.prune_layer
    budget = round(case.ratio * step.compressible)
    if case.policy == "budgeted":
        assert step.pruned == budget
        ref = bench.masked(0, step.selected, cut)
        if case.model == "oft":  # the patch's pruned rows are exact zeros; the reference still has them
            ref[1][:, 1 + step.selected] = 0
    else:
        deepest = step.reused[max(step.reused)]
        assert 0 < deepest <= budget
        if case.policy == "strict_guarded":
            assert deepest == budget and step.selected.unique().numel() == budget
        ref = bench.vanilla[0]
    assert step.compressible == 256 * (len(case.options["compress_views"]) if "compress_views" in case.options
                                       else bench.estimator(case).config.views)
    if "compress_views" in case.options:
        assert bool((step.selected < 256).all())  # the other view is never compressed
    assert step.relative_flops < 1.0
    _close(out, ref)


@pytest.mark.parametrize("case", PER_PARADIGM, ids=lambda c: c.id)
def test_ratio_zero_is_the_original_model(benches, case):
    bench = benches[case.model]
    kwargs = {**case.apply_kwargs(), "ratio": 0.0}
    with jnd_patch.apply(bench.model, bench.estimator(case), **kwargs) as handle:
        for f in (0, 1, 0):
            _equal(bench.step(f), bench.vanilla[f])
            assert handle.last_step.note == "ratio 0: original forward"
            assert handle.last_step.pruned == 0 and sum(handle.last_step.reused.values()) == 0


@pytest.mark.parametrize("case", PER_PATH, ids=lambda c: c.id)
def test_disabled_runs_the_unpatched_model_and_the_patch_resumes(benches, case):
    """Inside ``disabled()`` the outputs are the unpatched ones bit for bit and the episode is untouched;
    after it the next step compresses against the step before the block."""
    bench = benches[case.model]
    with jnd_patch.apply(bench.model, bench.estimator(case), **case.apply_kwargs()) as handle:
        bench.step(0)
        report, steps = handle.last_step, handle.state.step
        with handle.disabled() as same:
            assert same is handle and handle.active
            for f in (1, 0):
                _equal(bench.step(f), bench.vanilla[f])
        assert handle.last_step is report and handle.state.step == steps
        bench.step(0)
        step = handle.last_step
        assert step.step == steps and (step.pruned or max(step.reused.values())) > 0
