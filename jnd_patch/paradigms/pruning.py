"""Budgeted pruning (``budgeted``, Algorithm 2 / eq. 12): exactly ``round(ratio * N)`` visual tokens leave
the sequence at ``prune_layer`` and never enter the later layers' KV cache."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from .. import selection as sel
from ..errors import check_bool
from ..state import DecodeContext, EpisodeState, StepPlan
from .base import Paradigm, StepInputs
from .candidates import CandidateOptions, CandidateSets


def fill_pruned_plan(plan: StepPlan, pruned: torch.Tensor) -> None:
    """``pruned`` visual indices leave the sequence at ``plan.prune_layer``.

    Every layer runs the plugin's path (layers before ``prune_layer`` to record the
    action-to-vision attention on the full grid). After the cut the rows are the kept
    positions in order, so "causal over the rows" is the right mask and RoPE uses the
    kept positions' own cos/sin.
    """
    positions, prune_layer = plan.positions, plan.prune_layer
    plan.pruned = torch.sort(pruned.to(positions.device)).values
    gone = torch.zeros(plan.seq_len, dtype=torch.bool, device=positions.device)
    gone[plan.pruned + plan.vis_start] = True
    kept_after = positions[~gone]
    plan.keep_rows = {}
    for i in range(plan.first_layer, plan.last_layer + 1):
        full = i < prune_layer or not plan.pruned.numel()
        if i == prune_layer and not full:
            plan.keep_rows[i] = kept_after  # rows before the cut are all positions: indices == positions
        plan.kept[i] = positions if full else kept_after
        plan.mask[i] = None
        plan.reused[i] = plan.pruned[:0]
        if i < prune_layer:
            plan.text_row_index[i] = plan.text_pos
            plan.action_row_index[i] = plan.action_pos


class BudgetedPruning(Paradigm):
    """TopK of the safe candidates by the ranker's ``abs`` score, filled to the budget by score.

    Candidates: stable patches minus those the previous step's action queries attended to
    most (``k_protect`` = K_a). ``prune_first_step=True`` also prunes the first step, by score
    alone (Algorithm 2 itself does not prune then).
    """

    policy = "budgeted"
    score_kind = "abs"

    @dataclass(frozen=True)
    class Options(CandidateOptions):
        """``budgeted``: the candidate rule (``k_protect`` is K_a), the cut and the first step."""

        prune_layer: int = 3
        """The layer from which the pruned tokens are gone (the layers before it record action attention)."""
        prune_first_step: bool = False
        """Prune a step with no previous one by score alone (Algorithm 2 itself does not prune then)."""
        per_view_budget: bool = False
        """Split the budget evenly between the compressed views, each pruned from its own tokens: one
        ranking over all views may otherwise spend the whole kept budget on one camera."""

        def __post_init__(self) -> None:
            super().__post_init__()
            self._put("prune_first_step", check_bool("prune_first_step", self.prune_first_step))
            self._put("per_view_budget", check_bool("per_view_budget", self.per_view_budget))
            self._put("prune_layer", self._layer("prune_layer", self.prune_layer))

    options: Options

    def __init__(self, options: Options, **context: Any) -> None:
        super().__init__(options, **context)
        self.candidate_sets = CandidateSets(options, self.layout, self.resolved.views)
        device = self.resolved.compress_idx.device  # each view's visual indices, once (per_view_budget)
        self.view_idx = [self.layout.view_indices((v,), device) for v in self.resolved.views]

    def layer_options(self) -> dict[str, tuple[int, ...]]:
        return {"prune_layer": (self.options.prune_layer,)}

    def plan_layers(self, layers: dict[str, tuple[int, ...]]) -> dict[str, Any]:
        cut = layers["prune_layer"][0]
        # every layer runs the plugin's path: the layers before the cut record the action-to-vision attention
        return dict(prune_layer=cut, ranker_layer=self._ranker_layer(cut), first_layer=0, action_until=0)

    def plan_inputs(self) -> dict[str, Any]:
        return {**super().plan_inputs(), "pruning": True, "prune_layer": self.resolved.prune_layer}

    def start_plan(self, plan: StepPlan, features: torch.Tensor) -> None:
        fill_pruned_plan(plan, plan.positions[:0])

    def has_history(self, state: EpisodeState) -> bool:
        return state.prev_frames is not None and state.prev_action_attention is not None

    def compresses_without_history(self) -> bool:
        return self.options.prune_first_step

    def select(self, plan: StepPlan, step: StepInputs, state: EpisodeState) -> None:
        resolved, report = self.resolved, step.report
        blocked = resolved.blocked_idx
        if step.history:
            similarity, candidates, protected = self.candidate_sets.candidates(step.frames, state.prev_frames,
                                                                               state.prev_action_attention)
        else:  # opt-in first step: no temporal cue, every compressible position is a candidate
            similarity, protected, candidates = None, blocked[:0], resolved.compress_idx
            report.add_note("first step: pruned by score alone (prune_first_step=True)")
        scores = self.scores(step.features, similarity, report, state, plan.record.ranker_rows)
        if self.options.per_view_budget:
            pruned, n_safe = sel.per_view_prune_order(scores, candidates, resolved.budget, blocked, self.view_idx)
        else:
            pruned, n_safe = sel.prune_order(scores, candidates, resolved.budget, blocked)
        report.pruned = int(pruned.numel())
        report.candidates = int(candidates.numel())
        report.fallback = report.pruned - n_safe
        report.selected, report.protected, report.guard, report.scores = pruned, protected, blocked, scores
        fill_pruned_plan(plan, pruned)

    def decode_context(self, plan: StepPlan) -> DecodeContext | None:
        # the pruned layers' cache holds the kept positions only; decode steps record action rows
        return DecodeContext(plan.prune_layer, plan.seq_len, plan.kept[plan.last_layer])
