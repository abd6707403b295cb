"""The candidate rule of VLA-Cache (eq. 11 / Algorithms 1-2): temporally stable patches minus those the
previous step attended to most; its options and sizes, shared by ``soft``, ``strict_guarded`` and ``budgeted``."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .. import selection as sel
from ..errors import check_int, check_real
from ..layout import VisualLayout
from .base import ParadigmOptions

# VLA-Cache's candidate sizes per 256-token view (from its released code): OpenVLA keeps the
# 130 most stable patches (cosine >= tau) and protects the 120 most attended; OFT keeps 150
# stable per view and protects 100 over its two views (50 per view).
K_STABLE = {"openvla_oft": 150}
K_PROTECT = {"openvla_oft": 50}
DEFAULT_K_STABLE, DEFAULT_K_PROTECT = 130, 120


@dataclass(frozen=True)
class CandidateOptions(ParadigmOptions):
    """The candidate rule's options (sizes per 256-token view, scaled with the view size)."""

    tau: float = 0.996
    """A patch is stable when its cosine similarity to the previous frame's is >= tau."""
    k_stable: int | None = None
    """At most this many stable patches per view; None: VLA-Cache's value for the backbone (``K_STABLE``)."""
    k_protect: int | None = None
    """The most attended patches per view, left out of the candidates (K_a when pruning); a fixed budget
    (``strict_guarded``, ``budgeted``) still fills from them when the candidates fall short. None:
    ``K_PROTECT``'s value."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self._put("tau", check_real("tau", self.tau, -1.0, 1.0, hint=" (a cosine-similarity threshold)"))
        for name in ("k_stable", "k_protect"):
            value = getattr(self, name)
            if value is not None:
                self._put(name, check_int(name, value, 0,
                                          hint=" (tokens per 256-token view; None = the backbone's default)"))


class CandidateSets:
    """The candidate rule made concrete for one model: ``tau`` and the sizes for its backbone and view size."""

    def __init__(self, options: CandidateOptions, layout: VisualLayout, views: tuple[int, ...]) -> None:
        scale = layout.tokens_per_view / 256
        k_stable = options.k_stable if options.k_stable is not None else K_STABLE.get(layout.backbone,
                                                                                       DEFAULT_K_STABLE)
        k_protect = options.k_protect if options.k_protect is not None else K_PROTECT.get(layout.backbone,
                                                                                          DEFAULT_K_PROTECT)
        self.layout, self.views, self.tau = layout, views, options.tau
        self.k_stable, self.k_protect = round(k_stable * scale), round(k_protect * scale)

    def candidates(self, frames: torch.Tensor, prev_frames: torch.Tensor, attention: torch.Tensor
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(similarity (N,), stable minus protected, protected) per compressed view."""
        layout = self.layout
        per_view = layout.tokens_per_view
        prev_frames = prev_frames.to(frames.device)
        attention = attention.float().to(frames.device)
        sims, stable, protected = [], [], []
        for v in range(layout.views):
            if v not in self.views:  # never compressed: no similarity needed
                sims.append(frames.new_zeros(per_view))
                continue
            sim = sel.patch_similarity(frames[v], prev_frames[v], layout.patch)
            sims.append(sim)
            stable.append(sel.stable_set(sim, self.tau, self.k_stable) + v * per_view)
            view_attention = attention[v * per_view : (v + 1) * per_view]
            protected.append(sel.top_indices(view_attention, self.k_protect) + v * per_view)
        protected_all = torch.cat(protected)
        return torch.cat(sims), sel.set_difference(torch.cat(stable), protected_all), protected_all
