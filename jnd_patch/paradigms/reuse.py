"""Stale-KV reuse (``soft`` / ``strict_guarded``, Algorithm 1): reused tokens leave the sequence at the
controlled layers; their keys / values are the previous step's."""

from __future__ import annotations

import torch

from .. import selection as sel
from ..state import DecodeContext, EpisodeState, StepPlan
from .base import Paradigm, StepInputs


def fill_reuse_plan(plan: StepPlan, reuse_by_layer: dict[int, torch.Tensor]) -> None:
    """KV reuse: kept / reused / keep_rows per layer from the controlled layers' reuse sets.

    ``reuse_by_layer`` maps controlled layer -> visual indices; each set contains the
    previous one (they are prefixes of one order, ``selection.reuse_order``), so the
    sequence only shrinks with depth. Causal models need an explicit mask once rows are
    gone (a row sees the keys at positions <= its own, reused keys included).
    """
    positions = plan.positions
    current = positions[:0]
    kept = positions
    mask = None
    plan.keep_rows = {}
    for i in range(plan.first_layer, plan.last_layer + 1):
        if i in reuse_by_layer and reuse_by_layer[i].numel() > current.numel():
            current = torch.sort(reuse_by_layer[i].to(positions.device)).values  # prefixes of one order
            gone = torch.zeros(plan.seq_len, dtype=torch.bool, device=positions.device)
            gone[current + plan.vis_start] = True
            plan.keep_rows[i] = torch.nonzero(~gone[kept]).flatten()
            kept = positions[~gone]
            mask = positions[None, :] <= kept[:, None] if plan.causal else None
        plan.kept[i] = kept
        plan.mask[i] = mask
        plan.reused[i] = current
        plan.text_row_index[i] = torch.searchsorted(kept, plan.text_pos)
        if i < plan.action_until and plan.action_pos is not None:
            plan.action_row_index[i] = torch.searchsorted(kept, plan.action_pos)


class StaleKVReuse(Paradigm):
    """VLA-Cache-style reuse: candidates (stable minus attention-protected), ranked, cut per layer.

    ``soft`` reuses the best candidates only (it may fall short of the budget);
    ``strict_guarded`` fills exactly ``round(ratio * N)`` from the non-guarded rest
    (``selection.reuse_order``). Per controlled layer the count follows VLA-Cache's entropy
    schedule (``schedule="vla_cache"``) or is the same (``"uniform"``).
    """

    policies = ("soft", "strict_guarded")
    score_kind = "rel"

    def used_layer_options(self, layers, protect_layer, prune_layer):
        return {"layers": layers, "attn_layer": (protect_layer,)}

    def first_compressed_layer(self, layers, prune_layer):
        return layers[0]

    def first_planned_layer(self, schedule_from: int) -> int:
        # a ranker that reads action rows needs them from every layer before K, so from layer 0
        return 0 if self.ranker.needs_action_history else schedule_from

    def action_rows_until(self, first_compressed: int) -> int:
        return first_compressed if self.ranker.needs_action_history else 0

    def new_report(self, step: int):
        report = super().new_report(step)
        report.reused = {i: 0 for i in self.resolved.layers}
        return report

    def plan_inputs(self) -> dict:
        return {**super().plan_inputs(), "protect_layer": self.resolved.protect_layer,
                "record_entropy": self.settings.schedule == "vla_cache", "store_from": self.resolved.layers[0]}

    def start_plan(self, plan: StepPlan, features: torch.Tensor) -> None:
        fill_reuse_plan(plan, {})

    def has_history(self, state: EpisodeState) -> bool:
        return state.prev_frames is not None and state.prev_attention is not None and bool(state.kv)

    def layer_weights(self, state: EpisodeState) -> list[float]:
        """Relative reuse per controlled layer (deepest = 1): VLA-Cache's entropy schedule or uniform."""
        layers = self.resolved.layers
        if self.settings.schedule == "vla_cache" and state.prev_entropy is not None:
            offsets = [i - self.resolved.schedule_from for i in layers]
            return sel.entropy_schedule(state.prev_entropy, offsets, self.settings.growth)
        return [1.0] * len(layers)

    def guard(self, prev_attention: torch.Tensor) -> torch.Tensor:
        """Visual indices never reused: the other views, and (``strict_guarded``) the top
        ``guard_size`` of the previous step's text-to-vision attention."""
        resolved, settings = self.resolved, self.settings
        blocked = resolved.blocked_idx
        if settings.policy != "strict_guarded":
            return blocked
        allowed = prev_attention.clone()
        allowed[blocked] = float("-inf")
        size = sel.guard_size(resolved.compress_idx.numel(), resolved.budget, settings.guard_fraction)
        return torch.cat([blocked, sel.top_indices(allowed, size)])

    def select(self, plan: StepPlan, step: StepInputs, state: EpisodeState) -> None:
        """Algorithm 1: candidates, scores, budgets -> reuse set per controlled layer."""
        resolved, settings, report = self.resolved, self.settings, step.report
        prev_attention = state.prev_attention.float().to(step.features.device)
        similarity, candidates, protected = self.candidates(step.frames, state, prev_attention)
        guard = self.guard(prev_attention)
        scores = self.scores(step.features, similarity, report, state, plan.record.ranker_rows)
        order, n_safe = sel.reuse_order(scores, candidates, resolved.budget, settings.policy, guard)
        counts = sel.layer_budgets(settings.ratio, resolved.compress_idx.numel(), self.layer_weights(state))
        reuse = {i: order[: min(k, order.numel())] for i, k in zip(resolved.layers, counts, strict=True)}
        report.reused = {i: int(r.numel()) for i, r in reuse.items()}
        report.candidates = int(candidates.numel())
        report.fallback = max(0, report.reused[resolved.layers[-1]] - n_safe)
        report.selected, report.guard, report.protected = reuse[resolved.layers[-1]], guard, protected
        report.scores = scores
        fill_reuse_plan(plan, reuse)

    def commit(self, plan: StepPlan, state: EpisodeState) -> None:
        record = plan.record
        if not record.new_kv:
            return
        state.kv = record.new_kv
        state.prev_attention = record.protect_attention
        state.prev_entropy = torch.stack([record.entropy[i] for i in sorted(record.entropy)]) if record.entropy \
            else None
        state.final_visual = record.final_visual

    def decode_context(self, plan: StepPlan) -> DecodeContext | None:
        # a ranker reading action rows: the decode steps (every layer full) record them too
        return DecodeContext(plan.action_until, plan.seq_len, plan.positions) if plan.action_until else None
