"""``apply`` / ``remove`` and the handle that drives the hooks step by step."""

from __future__ import annotations

import inspect
import weakref
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from . import selection as sel
from .errors import JNDPatchError
from .estimators import JNDEstimator
from .flops import relative_flops
from .hooks import compat
from .hooks.install import ForwardPatch, replace_forward
from .hooks.reuse import attention_forward, layer_forward
from .layout import VisualLayout, resolve_model, scale_layer, scale_layers
from .rankers import RankInputs, check_ranker, rank
from .state import EpisodeState, StepPlan, StepReport

SCHEDULES = ("vla_cache", "uniform")
_PATCHED: weakref.WeakKeyDictionary[nn.Module, PatchHandle] = weakref.WeakKeyDictionary()


@dataclass(frozen=True)
class ReuseSettings:
    """Stale-KV reuse options. Layer indices are for a 32-layer backbone (scaled otherwise).

    ``k_stable`` / ``k_protect`` are per 256-token view and scale with the view size.
    """

    policy: str = "strict_guarded"
    ratio: float = 0.6
    ranker: str = "jnd"
    schedule: str = "vla_cache"
    layers: tuple[int, ...] = (2, 6, 9, 11)
    attn_layer: int = 15
    tau: float = 0.996
    k_stable: int = 130
    k_protect: int = 120
    guard_fraction: float = 0.1
    growth: float = 0.55
    seed: int = 0
    scale_layers: bool = True

    def __post_init__(self) -> None:
        if self.policy not in sel.POLICIES:
            raise JNDPatchError(f"unknown policy {self.policy!r}; use one of {sel.POLICIES}")
        if not isinstance(self.ratio, (int, float)) or not 0.0 <= float(self.ratio) < 1.0:
            raise JNDPatchError(f"ratio must be in [0, 1), got {self.ratio!r}")
        if self.schedule not in SCHEDULES:
            raise JNDPatchError(f"unknown schedule {self.schedule!r}; use one of {SCHEDULES}")
        if not self.layers:
            raise JNDPatchError("layers must name at least one controlled decoder layer")


@dataclass
class _Resolved:
    layers: tuple[int, ...]
    attn_layer: int
    own_from: int
    num_layers: int
    hidden: int
    intermediate: int
    k_stable: int
    k_protect: int


class PatchHandle:
    """Returned by :func:`apply`; also a context manager that removes the patch on exit."""

    def __init__(self, model: nn.Module, estimator: JNDEstimator | None, settings: ReuseSettings,
                 layout: VisualLayout | None) -> None:
        compat.check_version()
        resolved = resolve_model(model, layout)
        self.model, self.decoder, self.layout = model, resolved.decoder, resolved.layout
        self.settings = settings
        self.estimator = estimator
        check_ranker(settings.ranker, estimator)
        self._check_estimator()
        if estimator is not None:  # scores are computed next to the features, in the estimator's dtype
            estimator.to(next(self.decoder.parameters()).device).eval()
        self._cfg = self._resolve_layers()
        self.state = EpisodeState()
        self.last_step: StepReport | None = None
        self.plan: StepPlan | None = None
        self._pixel_values: torch.Tensor | None = None
        self._manual_frames: torch.Tensor | None = None
        self._frames_now: torch.Tensor | None = None
        self._in_prefill = False
        self._rng = torch.Generator().manual_seed(settings.seed)
        if model in _PATCHED or self.decoder in _PATCHED:
            raise JNDPatchError(
                f"jnd-patch is already applied to this {type(model).__name__}; call "
                "jnd_patch.remove(model) (or handle.remove()) before applying again"
            )
        self._patches: list[ForwardPatch] = []
        self._hooks: list[torch.utils.hooks.RemovableHandle] = []
        self._install()
        _PATCHED[model] = _PATCHED[self.decoder] = self

    # ---- public API -------------------------------------------------------------------
    def reset(self) -> None:
        """New episode: the next step is a full computation, nothing stale survives."""
        self.state.reset()
        self.plan = None
        self._pixel_values = self._manual_frames = None
        self.last_step = None

    def set_frame(self, frame: torch.Tensor) -> None:
        """Give the next step's camera frame(s) (views, 3, H, W) or (3, H, W) in [0, 1].

        Only needed for models without ``pixel_values`` (e.g. a bare language model).
        """
        self._manual_frames = frame[None] if frame.dim() == 3 else frame

    def remove(self) -> None:
        """Restore every patched forward and drop every hook; the model is the original again."""
        for p in reversed(self._patches):
            p.remove()
        for h in self._hooks:
            h.remove()
        self._patches, self._hooks = [], []
        for key in (self.model, self.decoder):
            if _PATCHED.get(key) is self:
                del _PATCHED[key]
        self.plan = None

    @property
    def last_frames(self) -> torch.Tensor | None:
        """(views, 3, H, W) RGB in [0, 1] of the last planned step (None at ratio 0)."""
        return self._frames_now

    @property
    def active(self) -> bool:
        return bool(self._patches)

    def __enter__(self) -> PatchHandle:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.remove()

    # ---- set-up -----------------------------------------------------------------------
    def _check_estimator(self) -> None:
        est, lay = self.estimator, self.layout
        if est is None:
            return
        if not isinstance(est, JNDEstimator):
            raise JNDPatchError(
                f"estimator must be a jnd_patch.JNDEstimator (from jnd_patch.load_estimator), got "
                f"{type(est).__name__}"
            )
        cfg, hidden = est.config, self.decoder.config.hidden_size
        problems = []
        if cfg.dim != hidden:
            problems.append(f"feature width {cfg.dim} != model hidden size {hidden}")
        if cfg.views != lay.views or cfg.grid != lay.grid:
            problems.append(f"{cfg.views} view(s) of grid {cfg.grid} != model's {lay.views} of {lay.grid}")
        if lay.backbone != "custom" and cfg.backbone not in (lay.backbone, "custom"):
            problems.append(f"trained for backbone {cfg.backbone!r}, model is {lay.backbone!r}")
        if problems:
            raise JNDPatchError(
                "estimator does not fit this model: " + "; ".join(problems)
                + ". Load an estimator trained for this checkpoint (or train one)."
            )

    def _resolve_layers(self) -> _Resolved:
        s, n = self.settings, len(self.decoder.layers)
        if s.scale_layers:
            layers, attn_layer = scale_layers(s.layers, n), scale_layer(s.attn_layer, n)
        else:
            layers, attn_layer = tuple(sorted(set(s.layers))), s.attn_layer
        if not all(0 < i < n for i in (*layers, attn_layer)):
            raise JNDPatchError(f"layer indices {layers} / attn_layer {attn_layer} outside 1..{n - 1}")
        scale = self.layout.tokens_per_view / 256
        cfg = self.decoder.config
        return _Resolved(layers, attn_layer, min(layers[0], attn_layer), n, cfg.hidden_size,
                         cfg.intermediate_size, round(s.k_stable * scale), round(s.k_protect * scale))

    def _install(self) -> None:
        get_plan = lambda: self.plan  # noqa: E731
        for idx, layer in enumerate(self.decoder.layers):
            self._patches.append(replace_forward(layer, layer_forward(layer, idx, get_plan)))
            self._patches.append(replace_forward(layer.self_attn, attention_forward(layer.self_attn, idx)))
        self._hooks.append(self.decoder.register_forward_pre_hook(self._before_decoder, with_kwargs=True))
        self._hooks.append(self.decoder.register_forward_hook(self._after_decoder, with_kwargs=True))
        if self.model is not self.decoder:
            self._model_signature = inspect.signature(self.model.forward)
            self._hooks.append(self.model.register_forward_pre_hook(self._before_model, with_kwargs=True))

    # ---- hooks ------------------------------------------------------------------------
    def _before_model(self, module: nn.Module, args: tuple, kwargs: dict) -> None:
        pv = kwargs.get("pixel_values")
        if pv is None and args:
            pv = self._model_signature.bind_partial(*args, **kwargs).arguments.get("pixel_values")
        if pv is not None:
            self._pixel_values = pv

    def _before_decoder(self, module: nn.Module, args: tuple, kwargs: dict) -> None:
        self.plan, self._in_prefill = None, False
        embeds = kwargs.get("inputs_embeds")
        ids = kwargs.get("input_ids", args[0] if args else None)
        x = embeds if embeds is not None else ids
        if x is None or x.shape[1] < self.layout.end:
            return  # a decode step: the original layers run it on the full cache
        if x.shape[0] != 1:
            raise JNDPatchError(
                f"batch size {x.shape[0]} is not supported: stale-KV reuse keeps one episode's state; "
                "run one observation per call (batch size 1)"
            )
        if compat.cache_length(compat.find_cache(kwargs)):
            raise JNDPatchError("a prefill with visual tokens must start from an empty KV cache")
        mask = kwargs.get("attention_mask")
        if mask is not None and mask.dim() == 2 and not bool(mask.all()):
            raise JNDPatchError("padded inputs are not supported; pass an all-ones attention_mask")
        if embeds is None:
            embeds = self.decoder.embed_tokens(ids)
        self._in_prefill = True
        self.plan = self._plan_step(embeds, kwargs.get("position_ids"))

    def _after_decoder(self, module: nn.Module, args: tuple, kwargs: dict, output: Any) -> None:
        plan, self.plan = self.plan, None
        if not self._in_prefill:
            return
        self._in_prefill = False
        st = self.state
        if plan is not None and plan.new_kv:  # the own path ran: commit what the next step reuses
            st.kv = plan.new_kv
            st.prev_attention = plan.attention
            st.prev_entropy = torch.stack([plan.entropy[i] for i in sorted(plan.entropy)])
            st.final_visual = plan.final_visual
        st.prev_frames = self._frames_now
        st.step += 1

    # ---- planning ---------------------------------------------------------------------
    def _current_frames(self) -> torch.Tensor | None:
        if self._manual_frames is not None:
            frames, self._manual_frames = self._manual_frames, None
            return frames
        if self._pixel_values is not None:
            frames = self.layout.frames(self._pixel_values)
            self._pixel_values = None
            return frames
        return None

    def _plan_step(self, embeds: torch.Tensor, position_ids: torch.Tensor | None) -> StepPlan | None:
        s, c, lay, st = self.settings, self._cfg, self.layout, self.state
        seq_len, n_vis = embeds.shape[1], lay.num_visual
        report = StepReport(step=st.step, policy=s.policy, ranker=s.ranker, num_visual=n_vis,
                            reused={i: 0 for i in c.layers})
        self.last_step = report
        if s.ratio == 0:
            report.note = "ratio 0: original forward"
            return None
        frames = self._current_frames()
        self._frames_now = frames
        if frames is None:
            raise JNDPatchError(
                "no camera frame for this step: call the model with pixel_values, or "
                "handle.set_frame(frame) before each step for models without them"
            )
        if position_ids is None:
            position_ids = torch.arange(seq_len, device=embeds.device)[None]
        cos, sin = compat.rotary_cos_sin(self.decoder, embeds, position_ids)
        common = dict(seq_len=seq_len, vis_start=lay.start, num_visual=n_vis, causal=not lay.bidirectional,
                      attn_layer=c.attn_layer, text_pos=lay.text_positions(seq_len, embeds.device),
                      cos=cos, sin=sin, prev_kv=st.kv, prev_final=st.final_visual)
        reuse: dict[int, torch.Tensor] = {}
        if not st.has_history:
            report.note = "full computation (no previous step)"
        else:
            reuse = self._select(embeds[0, lay.start:lay.end], frames, report)
        plan = StepPlan.build(reuse_by_layer=reuse, num_layers=c.num_layers, own_from=c.own_from,
                              device=embeds.device, **common)
        report.relative_flops = relative_flops(plan.tokens_per_layer(c.num_layers), seq_len,
                                               c.hidden, c.intermediate)
        return plan

    def _select(self, features: torch.Tensor, frames: torch.Tensor, report: StepReport) -> dict[int, torch.Tensor]:
        """Algorithm 1: candidates, scores, budgets -> reuse set per controlled layer."""
        s, c, lay, st = self.settings, self._cfg, self.layout, self.state
        n_vis, per_view = lay.num_visual, lay.tokens_per_view
        prev_frames = st.prev_frames.to(frames.device)
        sims, stable, protected = [], [], []
        prev_attn = st.prev_attention.float().to(frames.device)
        for v in range(lay.views):
            sim = sel.patch_similarity(frames[v], prev_frames[v], lay.patch)
            sims.append(sim)
            stable.append(sel.stable_set(sim, s.tau, c.k_stable) + v * per_view)
            protected.append(sel.top_indices(prev_attn[v * per_view:(v + 1) * per_view], c.k_protect) + v * per_view)
        similarity = torch.cat(sims)
        protected = torch.cat(protected)
        candidates = sel.set_difference(torch.cat(stable), protected)
        budget = round(s.ratio * n_vis)
        guard = prev_attn.new_empty(0, dtype=torch.long)
        if s.policy == "strict_guarded":
            guard = sel.top_indices(prev_attn, sel.guard_size(n_vis, budget, s.guard_fraction))
        scores = rank(s.ranker, RankInputs(features=features, similarity=similarity, estimator=self.estimator,
                                           score_kind="rel", generator=self._rng)).to(frames.device)
        order, n_safe = sel.reuse_order(scores, candidates, budget, s.policy, guard)
        weights = [1.0] * len(c.layers)
        if s.schedule == "vla_cache" and st.prev_entropy is not None:
            weights = sel.entropy_schedule(st.prev_entropy, [i - c.own_from for i in c.layers], s.growth)
        counts = sel.layer_budgets(s.ratio, n_vis, weights)
        device = features.device
        reuse = {i: order[: min(k, order.numel())].to(device) for i, k in zip(c.layers, counts, strict=True)}
        report.reused = {i: int(r.numel()) for i, r in reuse.items()}
        report.candidates = int(candidates.numel())
        report.fallback = max(0, report.reused[c.layers[-1]] - n_safe)
        report.selected = reuse[c.layers[-1]].cpu()
        report.guard = guard.cpu()
        report.protected = protected.cpu()
        report.scores = scores.detach().float().cpu()
        return reuse


def apply(model: nn.Module, estimator: JNDEstimator | None = None, policy: str = "strict_guarded",
          ratio: float = 0.6, *, ranker: str = "jnd", layout: VisualLayout | None = None,
          **options: Any) -> PatchHandle:
    """Patch a loaded Llama-based VLA in place; returns the handle (``.remove()`` undoes it).

    ``options`` are the remaining :class:`ReuseSettings` fields (schedule, layers, tau, ...).
    """
    unknown = set(options) - set(ReuseSettings.__dataclass_fields__)
    if unknown:
        raise JNDPatchError(f"unknown option(s) {sorted(unknown)}; see jnd_patch.ReuseSettings")
    settings = ReuseSettings(policy=policy, ratio=ratio, ranker=ranker, **options)
    return PatchHandle(model, estimator, settings, layout)


def remove(model: nn.Module) -> None:
    """Undo :func:`apply` on ``model``."""
    handle = _PATCHED.get(model)
    if handle is None:
        raise JNDPatchError(f"jnd-patch is not applied to this {type(model).__name__}")
    handle.remove()


__all__ = ["apply", "remove", "PatchHandle", "ReuseSettings"]
