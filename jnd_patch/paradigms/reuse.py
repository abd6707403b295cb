"""Stale-KV reuse (``soft`` / ``strict_guarded``, Algorithm 1): reused tokens leave the sequence at the
controlled layers; their keys / values are the previous step's."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from .. import selection as sel
from ..errors import check_real, check_str
from ..state import DecodeContext, EpisodeState, StepPlan, StepReport
from .base import Paradigm, ParadigmOptions, StepInputs
from .candidates import CandidateOptions, CandidateSets

SCHEDULES = ("vla_cache", "uniform")


@dataclass(frozen=True)
class ReuseOptions(ParadigmOptions):
    """What every KV-reuse paradigm reads: the controlled layers, the protection layer and the layer schedule."""

    layers: tuple[int, ...] = (2, 6, 9, 11)
    """The controlled layers: from each, its share of the reused tokens leaves the sequence."""
    attn_layer: int = 15
    """The layer whose text-to-vision attention the next step protects / guards by."""
    schedule: str = "vla_cache"
    """Reuse per controlled layer: VLA-Cache's entropy schedule (``"vla_cache"``) or the same (``"uniform"``)."""
    growth: float = 0.55
    """The damping of the entropy schedule's increases."""

    def __post_init__(self) -> None:
        super().__post_init__()
        check_str("schedule", self.schedule, SCHEDULES)
        self._put("layers", self._layers("layers", self.layers))
        self._put("attn_layer", self._layer("attn_layer", self.attn_layer))
        self._put("growth", check_real("growth", self.growth, 0.0, 1.0, hint=" (the damping of schedule increases)"))


@dataclass(frozen=True)
class GuardOptions(ParadigmOptions):
    """The guard of ``strict_guarded`` and ``jnd_threshold``."""

    guard_fraction: float = 0.1
    """The fraction of visual tokens never reused: the previous step's most attended (text-to-vision)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self._put("guard_fraction", check_real("guard_fraction", self.guard_fraction, 0.0, 1.0,
                                               hint=" (the fraction of visual tokens never reused)"))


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
    """What the KV-reuse paradigms share: the controlled layers, their schedule, the stored K/V; not a policy.

    Per controlled layer the count follows VLA-Cache's entropy schedule (``schedule="vla_cache"``)
    or is the same (``"uniform"``); the reuse sets are prefixes of one order, so they nest.
    """

    Options = ReuseOptions
    options: ReuseOptions
    score_kind = "rel"

    def layer_options(self) -> dict[str, tuple[int, ...]]:
        return {"layers": self.options.layers, "attn_layer": (self.options.attn_layer,)}

    def plan_layers(self, layers: dict[str, tuple[int, ...]]) -> dict[str, Any]:
        controlled, protect_layer = layers["layers"], layers["attn_layer"][0]
        ranker_layer = self._ranker_layer(controlled[0])
        # the schedule's layers are the paradigm's, never the ranker's: every ranker gets the same split
        schedule_from = min(controlled[0], protect_layer)
        # a ranker that reads action rows needs them from every layer before K, so from layer 0
        history = self.ranker.needs_action_history
        reads_attention = [ranker_layer] if ranker_layer >= 0 else []
        first = 0 if history else min([schedule_from, *reads_attention])
        return dict(layers=controlled, protect_layer=protect_layer, schedule_from=schedule_from,
                    ranker_layer=ranker_layer, first_layer=first, action_until=controlled[0] if history else 0)

    def new_report(self, step: int) -> StepReport:
        report = super().new_report(step)
        report.reused = {i: 0 for i in self.resolved.layers}
        return report

    def plan_inputs(self) -> dict[str, Any]:
        return {**super().plan_inputs(), "protect_layer": self.resolved.protect_layer,
                "record_entropy": self.options.schedule == "vla_cache", "entropy_from": self.resolved.schedule_from,
                "store_from": self.resolved.layers[0]}

    def start_plan(self, plan: StepPlan, features: torch.Tensor) -> None:
        fill_reuse_plan(plan, {})

    def has_history(self, state: EpisodeState) -> bool:
        return state.prev_frames is not None and state.prev_attention is not None and bool(state.kv)

    def layer_weights(self, state: EpisodeState) -> list[float]:
        """Relative reuse per controlled layer (deepest = 1): VLA-Cache's entropy schedule or uniform."""
        layers = self.resolved.layers
        if self.options.schedule == "vla_cache" and state.prev_entropy is not None:
            offsets = [i - self.resolved.schedule_from for i in layers]
            return sel.entropy_schedule(state.prev_entropy, offsets, self.options.growth)
        return [1.0] * len(layers)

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


class SoftReuse(StaleKVReuse):
    """``soft``: VLA-Cache-style candidates (stable minus attention-protected), ranked; the best candidates
    only are reused, so a step may fall short of the budget."""

    policy = "soft"

    @dataclass(frozen=True)
    class Options(ReuseOptions, CandidateOptions):
        """``soft``: the KV-reuse layers and the candidate rule."""

    options: Options

    def __init__(self, options: Options, **context: Any) -> None:
        super().__init__(options, **context)
        self.candidate_sets = CandidateSets(options, self.layout, self.resolved.views)

    def guard(self, prev_attention: torch.Tensor) -> torch.Tensor:
        """Visual indices never reused: the views not compressed."""
        return self.resolved.blocked_idx

    def select(self, plan: StepPlan, step: StepInputs, state: EpisodeState) -> None:
        """Algorithm 1: candidates, scores, budgets -> reuse set per controlled layer."""
        resolved, report = self.resolved, step.report
        prev_attention = state.prev_attention.float().to(step.features.device)
        similarity, candidates, protected = self.candidate_sets.candidates(step.frames, state.prev_frames,
                                                                           prev_attention)
        guard = self.guard(prev_attention)
        scores = self.scores(step.features, similarity, report, state, plan.record.ranker_rows)
        order, n_safe = sel.reuse_order(scores, candidates, resolved.budget, self.policy, guard)
        counts = sel.layer_budgets(self.ratio, resolved.compress_idx.numel(), self.layer_weights(state))
        reuse = {i: order[: min(k, order.numel())] for i, k in zip(resolved.layers, counts, strict=True)}
        report.reused = {i: int(r.numel()) for i, r in reuse.items()}
        report.candidates = int(candidates.numel())
        report.fallback = max(0, report.reused[resolved.layers[-1]] - n_safe)
        report.selected, report.guard, report.protected = reuse[resolved.layers[-1]], guard, protected
        report.scores = scores
        fill_reuse_plan(plan, reuse)


class StrictGuardedReuse(SoftReuse):
    """``strict_guarded``: ``soft``, filled to exactly ``round(ratio * N)`` from the non-guarded rest
    (``selection.reuse_order``); the guard is the previous step's most attended tokens."""

    policy = "strict_guarded"

    @dataclass(frozen=True)
    class Options(SoftReuse.Options, GuardOptions):
        """``strict_guarded``: ``soft``'s options and the guard."""

    options: Options

    def guard(self, prev_attention: torch.Tensor) -> torch.Tensor:
        """The views not compressed, and the top ``guard_size`` of the previous step's text-to-vision attention."""
        resolved = self.resolved
        blocked = resolved.blocked_idx
        allowed = prev_attention.clone()
        allowed[blocked] = float("-inf")
        size = sel.guard_size(resolved.compress_idx.numel(), resolved.budget, self.options.guard_fraction)
        return torch.cat([blocked, sel.top_indices(allowed, size)])
