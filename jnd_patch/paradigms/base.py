"""What every compression paradigm shares: the resolved layers, the step's inputs, candidates and scores.

A paradigm (stale-KV reuse, budgeted pruning, JND-threshold reuse, ...) is one subclass of
:class:`Paradigm` in its own module, listed once in ``paradigms.PARADIGMS``. It owns the
checks of its own settings, which layers it controls, when a step may compress, how it
selects, how it fills the :class:`~jnd_patch.state.StepPlan` the hooks execute, and what
the episode keeps for the next step. The handle (``jnd_patch.patch``) only installs the
hooks and drives them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import torch
from torch import nn

from .. import selection as sel
from ..errors import JNDPatchError, SettingsError, check_real
from ..estimators import JNDEstimator
from ..layout import VisualLayout, scale_layer, scale_layers
from ..rankers import Ranker, RankInputs, rank, temporal_guide
from ..state import DecodeContext, EpisodeState, StepPlan, StepReport

if TYPE_CHECKING:
    from ..settings import PatchSettings

# VLA-Cache's candidate sizes per 256-token view (from its released code): OpenVLA keeps the
# 130 most stable patches (cosine >= tau) and protects the 120 most attended; OFT keeps 150
# stable per view and protects 100 over its two views (50 per view).
K_STABLE = {"openvla_oft": 150}
K_PROTECT = {"openvla_oft": 50}
DEFAULT_K_STABLE, DEFAULT_K_PROTECT = 130, 120


@dataclass(frozen=True)
class ResolvedLayers:
    """The settings made concrete for one model: layer indices after scaling, sizes, index sets."""

    layers: tuple[int, ...]  # controlled layers (KV reuse)
    protect_layer: int  # text-to-vision protection attention (KV reuse; ``attn_layer``)
    prune_layer: int
    ranker_layer: int  # K-1 for rankers reading this forward's attention; -1: none
    first_layer: int  # first layer the plugin runs (the earlier ones run transformers' forward)
    schedule_from: int  # first layer whose entropy the vla_cache schedule reads (KV reuse)
    action_until: int  # KV reuse: action rows recorded at layers < this (vla_pruner); 0: none
    num_layers: int
    hidden: int
    intermediate: int
    k_stable: int  # per view, scaled to the view size
    k_protect: int
    views: tuple[int, ...]  # compressed views
    compress_idx: torch.Tensor  # their visual indices
    blocked_idx: torch.Tensor  # visual indices never compressed (the other views)
    budget: int  # visual tokens compressed per step (deepest layer)


@dataclass
class StepInputs:
    """What one step's selection reads besides the episode state (N = visual tokens of all views)."""

    features: torch.Tensor  # (N, D) projected visual tokens entering the decoder
    frames: torch.Tensor  # (views, 3, H, W) RGB in [0, 1]
    report: StepReport  # filled by the selection
    history: bool  # the previous step left what the paradigm reads


class Paradigm:
    """One way of compressing the visual tokens; one instance per patch handle.

    Class attributes say what a subclass is; its methods are called by the handle in this
    order per prefill: ``plan_inputs`` / ``start_plan`` (the uncompressed plan),
    ``has_history``, ``select`` (fills the plan, possibly from inside the forward), then,
    once the forward is done and finite, ``commit`` and ``decode_context``.
    """

    policies: ClassVar[tuple[str, ...]] = ()  # the ``policy=`` names it implements
    score_kind: ClassVar[str] = "rel"  # the estimator score its rankers read
    ratio_closed: ClassVar[bool] = False  # ratio 1 allowed (a cap rather than a fraction)
    ratio_hint: ClassVar[str] = " (the fraction of visual tokens compressed)"

    # ---- settings (called from PatchSettings, before any model is seen) -------------------------
    @classmethod
    def check_ratio(cls, ratio: Any) -> float:
        return check_real("ratio", ratio, 0.0, 1.0, high_open=not cls.ratio_closed, hint=cls.ratio_hint)

    @classmethod
    def check_ranker_role(cls, ranker_name: str, policy: str) -> None:
        """Refuse a ranker that means nothing under this paradigm (all mean something by default)."""

    @classmethod
    def check_margin(cls, margin: float, policy: str) -> None:
        if margin != 1.0:
            raise SettingsError(f"margin applies to policy='jnd_threshold' only, got margin={margin!r} with "
                                f"policy={policy!r}; drop margin or use policy='jnd_threshold'")

    @classmethod
    def check_estimator(cls, estimator: JNDEstimator | None) -> None:
        """Refuse a missing estimator where the paradigm itself reads one (rankers check their own)."""

    # ---- set-up ---------------------------------------------------------------------------------
    def __init__(self, settings: PatchSettings, layout: VisualLayout, decoder: nn.Module, ranker: Ranker,
                 estimator: JNDEstimator | None, generator: torch.Generator) -> None:
        self.settings, self.layout, self.ranker = settings, layout, ranker
        self.estimator, self.generator = estimator, generator
        self.resolved = self._resolve(decoder)

    def used_layer_options(self, layers: tuple[int, ...], protect_layer: int, prune_layer: int
                           ) -> dict[str, tuple[int, ...]]:
        """The layer options this paradigm reads (they must be inside the decoder)."""
        raise NotImplementedError

    def first_compressed_layer(self, layers: tuple[int, ...], prune_layer: int) -> int:
        """K: the first layer with fewer rows (attention rankers read layer K-1)."""
        raise NotImplementedError

    def first_planned_layer(self, schedule_from: int) -> int:
        """The first layer the plugin runs itself."""
        raise NotImplementedError

    def _resolve(self, decoder: nn.Module) -> ResolvedLayers:
        settings, layout, n = self.settings, self.layout, len(decoder.layers)
        if settings.scale_layers:
            layers, protect_layer = scale_layers(settings.layers, n), scale_layer(settings.attn_layer, n)
            prune_layer = scale_layer(settings.prune_layer, n)
        else:
            layers = tuple(sorted(set(settings.layers)))
            protect_layer, prune_layer = settings.attn_layer, settings.prune_layer
        for name, idx in self.used_layer_options(layers, protect_layer, prune_layer).items():
            if not all(0 < i < n for i in idx):
                raise JNDPatchError(f"{name} {idx if len(idx) > 1 else idx[0]} outside 1..{n - 1} for this "
                                    f"{n}-layer decoder (indices after scaling; "
                                    f"scale_layers={settings.scale_layers})")
        views = settings.compress_views if settings.compress_views is not None else tuple(range(layout.views))
        if not all(0 <= v < layout.views for v in views):
            raise JNDPatchError(f"compress_views {views} outside the model's views 0..{layout.views - 1}")
        first = self.first_compressed_layer(layers, prune_layer)
        ranker_layer = first - 1 if self.ranker.needs_attention else -1
        schedule_from = min(layers[0], protect_layer, *([ranker_layer] if ranker_layer >= 0 else []))
        scale = layout.tokens_per_view / 256
        k_stable = settings.k_stable if settings.k_stable is not None else K_STABLE.get(layout.backbone,
                                                                                         DEFAULT_K_STABLE)
        k_protect = settings.k_protect if settings.k_protect is not None else K_PROTECT.get(layout.backbone,
                                                                                            DEFAULT_K_PROTECT)
        device = next(decoder.parameters()).device
        blocked = tuple(v for v in range(layout.views) if v not in views)
        return ResolvedLayers(
            layers=layers, protect_layer=protect_layer, prune_layer=prune_layer, ranker_layer=ranker_layer,
            first_layer=self.first_planned_layer(schedule_from), schedule_from=schedule_from,
            action_until=self.action_rows_until(first), num_layers=n, hidden=decoder.config.hidden_size,
            intermediate=decoder.config.intermediate_size, k_stable=round(k_stable * scale),
            k_protect=round(k_protect * scale), views=views, compress_idx=layout.view_indices(views, device),
            blocked_idx=layout.view_indices(blocked, device),
            budget=round(settings.ratio * len(views) * layout.tokens_per_view),
        )

    def action_rows_until(self, first_compressed: int) -> int:
        """Layers before this record the action queries' rows in addition to what the paradigm does."""
        return 0

    # ---- per step -------------------------------------------------------------------------------
    def new_report(self, step: int) -> StepReport:
        return StepReport(step=step, policy=self.settings.policy, ranker=self.ranker.name,
                          num_visual=self.layout.num_visual, compressible=int(self.resolved.compress_idx.numel()))

    def plan_inputs(self) -> dict[str, Any]:
        """The ``StepPlan`` fields this paradigm sets for a prefill."""
        resolved = self.resolved
        return dict(first_layer=resolved.first_layer, ranker_layer=resolved.ranker_layer,
                    record_prefill_row=self.ranker.needs_prefill_row, action_until=resolved.action_until,
                    entropy_from=resolved.schedule_from, prune_layer=resolved.prune_layer)

    def start_plan(self, plan: StepPlan, features: torch.Tensor) -> None:
        """Lay out the plan uncompressed (its layers run in full until ``select`` fills it)."""
        raise NotImplementedError

    def has_history(self, state: EpisodeState) -> bool:
        """Whether the previous step left what this paradigm's selection reads."""
        raise NotImplementedError

    def compresses_without_history(self) -> bool:
        """Whether a step with no previous one is compressed anyway."""
        return False

    def select(self, plan: StepPlan, step: StepInputs, state: EpisodeState) -> None:
        """Choose this step's compressed tokens, fill ``plan`` with them and write ``step.report``."""
        raise NotImplementedError

    def commit(self, plan: StepPlan, state: EpisodeState) -> None:
        """A finished, finite prefill: keep what the next step reads."""

    def decode_context(self, plan: StepPlan) -> DecodeContext | None:
        """Where the KV cache stands after this prefill, if its decode steps run the plugin's path."""
        return None

    # ---- shared selection pieces ----------------------------------------------------------------
    def candidates(self, frames: torch.Tensor, state: EpisodeState, attention: torch.Tensor
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(similarity (N,), stable minus protected, protected) per compressed view (eq. 11 / Alg. 1-2)."""
        resolved, layout, settings = self.resolved, self.layout, self.settings
        per_view = layout.tokens_per_view
        prev_frames = state.prev_frames.to(frames.device)
        attention = attention.float().to(frames.device)
        sims, stable, protected = [], [], []
        for v in range(layout.views):
            if v not in resolved.views:  # never compressed: no similarity needed
                sims.append(frames.new_zeros(per_view))
                continue
            sim = sel.patch_similarity(frames[v], prev_frames[v], layout.patch)
            sims.append(sim)
            stable.append(sel.stable_set(sim, settings.tau, resolved.k_stable) + v * per_view)
            view_attention = attention[v * per_view : (v + 1) * per_view]
            protected.append(sel.top_indices(view_attention, resolved.k_protect) + v * per_view)
        protected_all = torch.cat(protected)
        return torch.cat(sims), sel.set_difference(torch.cat(stable), protected_all), protected_all

    def scores(self, features: torch.Tensor, similarity: torch.Tensor | None, report: StepReport,
               state: EpisodeState, layer_rows: dict[str, torch.Tensor]) -> torch.Tensor:
        """The ranker's scores over all N visual tokens; views not compressed get -inf.

        ``similarity`` is None on a first step (no previous frame); ``layer_rows``: this
        forward's layer K-1 attention rows (attention rankers only).
        """
        idx, n_vis = self.resolved.compress_idx, self.layout.num_visual
        sub = lambda t: None if t is None else t.to(features.device)[..., idx]  # noqa: E731
        guide = None
        if self.ranker.needs_action_history:
            guide = temporal_guide(state.action_history, self.settings.pruner_decay)
        inputs = RankInputs(features=features[idx], similarity=None if similarity is None else similarity[idx].float(),
                            estimator=self.estimator, score_kind=self.score_kind, generator=self.generator,
                            budget=self.resolved.budget, last_row=sub(layer_rows.get("last_row")),
                            text_rows=sub(layer_rows.get("text_rows")),
                            prefill_row=sub(layer_rows.get("prefill_row")), action_guide=sub(guide))
        scores = torch.full((n_vis,), float("-inf"), device=features.device)
        scores[idx] = rank(self.ranker, inputs).to(features.device).float()
        report.add_note(*inputs.notes)
        return scores
