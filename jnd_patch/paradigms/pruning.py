"""Budgeted pruning (``budgeted``, Algorithm 2 / eq. 12): exactly ``round(ratio * N)`` visual tokens leave
the sequence at ``prune_layer`` and never enter the later layers' KV cache."""

from __future__ import annotations

import torch

from .. import selection as sel
from ..state import DecodeContext, EpisodeState, StepPlan
from .base import Paradigm, StepInputs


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

    policies = ("budgeted",)
    score_kind = "abs"

    def used_layer_options(self, layers, protect_layer, prune_layer):
        return {"prune_layer": (prune_layer,)}

    def first_compressed_layer(self, layers, prune_layer):
        return prune_layer

    def first_planned_layer(self, schedule_from: int) -> int:
        return 0  # the layers before the cut record the action-to-vision attention

    def plan_inputs(self) -> dict:
        return {**super().plan_inputs(), "pruning": True}

    def start_plan(self, plan: StepPlan, features: torch.Tensor) -> None:
        fill_pruned_plan(plan, plan.positions[:0])

    def has_history(self, state: EpisodeState) -> bool:
        return state.prev_frames is not None and state.prev_action_attention is not None

    def compresses_without_history(self) -> bool:
        return self.settings.prune_first_step

    def select(self, plan: StepPlan, step: StepInputs, state: EpisodeState) -> None:
        resolved, report = self.resolved, step.report
        blocked = resolved.blocked_idx
        if step.history:
            similarity, candidates, protected = self.candidates(step.frames, state, state.prev_action_attention)
        else:  # opt-in first step: no temporal cue, every compressible position is a candidate
            similarity, protected, candidates = None, blocked[:0], resolved.compress_idx
            report.add_note("first step: pruned by score alone (prune_first_step=True)")
        scores = self.scores(step.features, similarity, report, state, plan.record.ranker_rows)
        pruned, n_safe = sel.prune_order(scores, candidates, resolved.budget, blocked)
        report.pruned = int(pruned.numel())
        report.candidates = int(candidates.numel())
        report.fallback = report.pruned - n_safe
        report.selected, report.protected, report.guard, report.scores = pruned, protected, blocked, scores
        fill_pruned_plan(plan, pruned)

    def decode_context(self, plan: StepPlan) -> DecodeContext | None:
        # the pruned layers' cache holds the kept positions only; decode steps record action rows
        return DecodeContext(plan.prune_layer, plan.seq_len, plan.kept[plan.last_layer])
