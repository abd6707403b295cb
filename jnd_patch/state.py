"""Per-episode state, the per-step plan the hooks execute, and the per-step report."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch


@dataclass
class StepReport:
    """What the patch did in one control step (``handle.last_step``)."""

    step: int
    policy: str
    ranker: str
    num_visual: int
    reused: dict[int, int] = field(default_factory=dict)  # layer -> visual positions reused
    pruned: int = 0
    candidates: int = 0
    fallback: int = 0
    relative_flops: float = 1.0
    note: str = ""
    selected: torch.Tensor | None = None  # visual indices compressed at the deepest layer
    guard: torch.Tensor | None = None  # visual indices that could not be compressed
    protected: torch.Tensor | None = None  # visual indices protected by attention (never candidates)
    scores: torch.Tensor | None = None  # (N,) the ranker's order score, higher = compressed first


@dataclass
class EpisodeState:
    """Everything carried from one control step to the next; ``reset()`` forgets it all."""

    step: int = 0
    prev_frames: torch.Tensor | None = None  # (views, 3, H, W)
    prev_attention: torch.Tensor | None = None  # (N,) text-to-vision, previous prefill
    prev_entropy: torch.Tensor | None = None  # (layers recorded,) mean text-row entropy
    kv: dict[int, tuple[torch.Tensor, torch.Tensor]] = field(default_factory=dict)  # visual K/V per layer
    final_visual: torch.Tensor | None = None  # (1, N, D) last-layer output at visual positions

    def reset(self) -> None:
        self.step = 0
        self.prev_frames = self.prev_attention = self.prev_entropy = self.final_visual = None
        self.kv = {}

    @property
    def has_history(self) -> bool:
        return self.prev_frames is not None and self.prev_attention is not None and bool(self.kv)


@dataclass
class StepPlan:
    """One prefill as the patched layers run it.

    For every layer ``i >= own_from`` the layer runs the plugin's own path: ``kept[i]``
    are the absolute positions still in the hidden-state sequence, ``reused[i]`` the
    visual indices whose K/V come from the previous step. ``drop[i]`` (controlled layers
    only) indexes, within the previous layer's kept positions, those that stay.
    """

    seq_len: int
    vis_start: int
    num_visual: int
    own_from: int
    last_layer: int
    causal: bool
    attn_layer: int
    text_pos: torch.Tensor
    cos: torch.Tensor
    sin: torch.Tensor
    kept: dict[int, torch.Tensor] = field(default_factory=dict)
    reused: dict[int, torch.Tensor] = field(default_factory=dict)
    drop: dict[int, torch.Tensor] = field(default_factory=dict)
    text_rows: dict[int, torch.Tensor] = field(default_factory=dict)
    rope: dict[int, tuple[torch.Tensor, torch.Tensor]] = field(default_factory=dict)  # (cos, sin) at kept
    mask: dict[int, torch.Tensor | None] = field(default_factory=dict)  # causal mask kept x all, if ragged
    prev_kv: dict[int, tuple[torch.Tensor, torch.Tensor]] = field(default_factory=dict)
    prev_final: torch.Tensor | None = None
    # Filled while the forward runs, committed to EpisodeState when it completes.
    new_kv: dict[int, tuple[torch.Tensor, torch.Tensor]] = field(default_factory=dict)
    entropy: dict[int, torch.Tensor] = field(default_factory=dict)
    attention: torch.Tensor | None = None
    final_visual: torch.Tensor | None = None

    @classmethod
    def build(
        cls,
        *,
        reuse_by_layer: dict[int, torch.Tensor],
        num_layers: int,
        own_from: int,
        device: torch.device,
        **common,
    ) -> StepPlan:
        """Derive kept/reused/drop per layer from the reuse sets of the controlled layers.

        ``reuse_by_layer`` maps controlled layer -> visual indices; sets must grow with depth.
        """
        plan = cls(own_from=own_from, last_layer=num_layers - 1, **common)
        positions = torch.arange(plan.seq_len, device=device)
        current = torch.empty(0, dtype=torch.long, device=device)
        kept = positions
        rope, mask = (plan.cos, plan.sin), None
        for i in range(own_from, num_layers):
            if i in reuse_by_layer and reuse_by_layer[i].numel() > current.numel():
                new = reuse_by_layer[i].to(device)
                if not torch.isin(current, new).all():
                    raise ValueError("reuse sets must grow with depth")
                current = torch.sort(new).values
                gone = torch.zeros(plan.seq_len, dtype=torch.bool, device=device)
                gone[current + plan.vis_start] = True
                plan.drop[i] = torch.nonzero(~gone[kept]).flatten()
                kept = positions[~gone]
                rope = (plan.cos[:, kept], plan.sin[:, kept])
                mask = positions[None, :] <= kept[:, None] if plan.causal else None
            plan.kept[i] = kept
            plan.rope[i] = rope
            plan.mask[i] = mask
            plan.reused[i] = current
            plan.text_rows[i] = torch.searchsorted(kept, plan.text_pos)
        return plan

    def tokens_per_layer(self, num_layers: int) -> list[int]:
        return [self.seq_len if i < self.own_from else int(self.kept[i].numel()) for i in range(num_layers)]
