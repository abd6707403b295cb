"""Token-selection math (Algorithm 1 of the paper) as plain tensor functions.

Nothing here knows about models or hooks: inputs are frames, score vectors and index
sets, outputs are index tensors. Index tensors are 1-D ``torch.long`` over the visual
tokens of one view or of all views (0 .. N-1).
"""

from __future__ import annotations

import math

import torch

POLICIES = ("soft", "strict_guarded")  # budget policies of ``reuse_order``


def frame_patches(frame: torch.Tensor, patch: int) -> torch.Tensor:
    """(3, H, W) frame -> (H/p * W/p, 3*p*p) flattened patches in row-major grid order."""
    c, h, w = frame.shape
    if h % patch or w % patch:
        raise ValueError(f"frame {h}x{w} is not divisible into {patch}px patches")
    x = frame.reshape(c, h // patch, patch, w // patch, patch)
    return x.permute(1, 3, 0, 2, 4).reshape((h // patch) * (w // patch), c * patch * patch)


def patch_similarity(current: torch.Tensor, previous: torch.Tensor, patch: int = 14) -> torch.Tensor:
    """Cosine similarity of aligned RGB patches of two (3, H, W) frames -> (N,)."""
    a = frame_patches(current.float(), patch)
    b = frame_patches(previous.float(), patch)
    return torch.nn.functional.cosine_similarity(a, b, dim=1, eps=1e-8)


def top_indices(values: torch.Tensor, k: int, among: torch.Tensor | None = None) -> torch.Tensor:
    """Indices of the ``k`` largest ``values`` (restricted to ``among``), best first.

    Ties break by lower index so selections are deterministic.
    """
    idx = torch.arange(values.numel(), device=values.device) if among is None else among
    if idx.numel() == 0 or k <= 0:
        return idx[:0]
    order = torch.sort(values[idx], descending=True, stable=True).indices
    return idx[order[: min(k, idx.numel())]]


def stable_set(similarity: torch.Tensor, tau: float, k_stable: int) -> torch.Tensor:
    """Eq. 11: patches with similarity >= tau, at most ``k_stable`` of them by similarity."""
    above = torch.nonzero(similarity >= tau).flatten()
    return top_indices(similarity, k_stable, among=above)


def set_difference(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Elements of ``a`` not in ``b``, in the order of ``a``."""
    return a[~torch.isin(a, b)]


def guard_size(num_visual: int, budget: int, guard_fraction: float) -> int:
    """Size of the never-reused guard set for ``strict_guarded``.

    Rule: the top ``floor(guard_fraction * N)`` positions of previous-step text-to-vision
    attention, shrunk to ``N - budget`` when the budget needs the room. With the default
    fraction 0.1 every budget up to 0.9 * N keeps the full guard, and every budget < N is
    feasible.
    """
    return max(0, min(math.floor(guard_fraction * num_visual), num_visual - budget))


def reuse_order(
    scores: torch.Tensor,
    candidates: torch.Tensor,
    budget: int,
    policy: str,
    guard: torch.Tensor,
) -> tuple[torch.Tensor, int]:
    """Visual positions to reuse, highest priority first, and how many are safe candidates.

    ``soft``: TopK of the candidates by score (may fall short of ``budget``).
    ``strict_guarded``: the same, then filled to exactly ``budget`` from the fallback pool
    (all positions minus the guard minus those already taken), again by score.
    Every layer's reuse set is a prefix of the returned order (the schedule only grows).
    """
    if policy not in POLICIES:
        raise ValueError(f"unknown reuse policy {policy!r}; use one of {POLICIES}")
    n = scores.numel()
    if not 0 <= budget < n + 1:
        raise ValueError(f"budget {budget} outside [0, {n}]")
    safe = top_indices(scores, budget, among=set_difference(candidates, guard))
    if policy == "soft" or safe.numel() == budget:
        return safe, safe.numel()
    pool = torch.ones(n, dtype=torch.bool, device=scores.device)
    pool[guard] = False
    pool[safe] = False
    fill = top_indices(scores, budget - safe.numel(), among=torch.nonzero(pool).flatten())
    if safe.numel() + fill.numel() != budget:
        raise ValueError(
            f"strict_guarded cannot reach budget {budget}: guard of {guard.numel()} leaves "
            f"{n - guard.numel()} positions"
        )
    return torch.cat([safe, fill]), safe.numel()


def prune_order(
    scores: torch.Tensor, candidates: torch.Tensor, budget: int, blocked: torch.Tensor
) -> tuple[torch.Tensor, int]:
    """Eq. 12 (``budgeted``): exactly ``budget`` positions to prune, and how many are candidates.

    TopK of the safe candidates by score; when they are fewer than the budget, all of them
    plus the best-scoring other positions. ``blocked`` positions are never pruned.
    """
    return reuse_order(scores, candidates, budget, "strict_guarded", blocked)


def per_view_prune_order(
    scores: torch.Tensor, candidates: torch.Tensor, budget: int, blocked: torch.Tensor, views: list[torch.Tensor]
) -> tuple[torch.Tensor, int]:
    """``prune_order`` within each view: ``budget`` split as evenly as the views allow (the first
    views take the remainder), each view's share pruned from its own positions only, so every view
    keeps its share of the tokens; ``views`` holds each compressed view's visual indices."""
    k = len(views)
    shares = [budget // k + (i < budget % k) for i in range(k)]
    parts, n_safe = [], 0
    for own, share in zip(views, shares, strict=True):
        outside = torch.ones(scores.numel(), dtype=torch.bool, device=scores.device)
        outside[own] = False
        fenced = torch.unique(torch.cat([blocked, torch.nonzero(outside).flatten()]))
        pruned, safe = prune_order(scores, candidates, share, fenced)
        parts.append(pruned)
        n_safe += safe
    return torch.cat(parts), n_safe


def layer_budgets(ratio: float, num_visual: int, weights: list[float]) -> list[int]:
    """Per controlled layer reuse counts: ``round(ratio * N * w)``, non-decreasing, deepest = ratio * N.

    ``weights`` are relative depths of the schedule in [0, 1] with the last equal to 1.
    """
    return layer_counts(round(ratio * num_visual), weights)


def layer_counts(deepest: int, weights: list[float]) -> list[int]:
    """Per controlled layer counts ``round(deepest * w)``, non-decreasing, the last exactly ``deepest``.

    Split from ``layer_budgets`` so a policy whose deepest count is not a ratio (``jnd_threshold``)
    gets the same schedule.
    """
    out, prev = [], 0
    for w in weights:
        prev = max(prev, min(deepest, round(deepest * float(w))))
        out.append(prev)
    if out:
        out[-1] = deepest
    return out


def entropy_schedule(entropies: torch.Tensor, controlled: list[int], growth: float = 0.55) -> list[float]:
    """VLA-Cache's layer schedule from per-layer attention entropy.

    ``entropies`` holds one mean entropy per recorded layer (in depth order) and
    ``controlled`` the positions of the controlled layers in it. Reuse = 1 - min-max
    normalised entropy, increases damped by ``growth``; then made non-decreasing over the
    controlled layers and scaled so the deepest one is 1. Degenerate input (constant, or NaN / inf,
    which the patch never stores) -> uniform.
    """
    e = entropies.float()
    if not bool(torch.isfinite(e).all()):
        return [1.0] * len(controlled)
    reuse = 1.0 - (e - e.min()) / (e.max() - e.min() + 1e-10)
    for i in range(1, reuse.numel()):
        delta = reuse[i] - reuse[i - 1]
        if delta > 0:
            reuse[i] = reuse[i - 1] + delta * growth
    w = torch.cummax(reuse[controlled], dim=0).values
    if w.numel() == 0 or float(w[-1]) <= 1e-6:
        return [1.0] * len(controlled)
    return (w / w[-1]).tolist()


def causal_bias(q_pos: torch.Tensor, key_len: int) -> torch.Tensor:
    """(t, key_len) additive causal mask (0 / -inf) for query rows at absolute positions ``q_pos``.

    Built once per forward for rows recorded at many layers (``StepPlan.text_bias``).
    """
    key_pos = torch.arange(key_len, device=q_pos.device)
    return torch.zeros(q_pos.numel(), key_len, dtype=torch.float32, device=q_pos.device).masked_fill_(
        key_pos[None, :] > q_pos[:, None], float("-inf"))


def attention_probs(
    q: torch.Tensor, k: torch.Tensor, bias: torch.Tensor | None, scale: float | None = None
) -> torch.Tensor:
    """Softmax attention of query rows (H, t, hd) over keys (H, L, hd), in float32.

    ``bias``: additive (t, L) mask (``causal_bias``; None: every row sees every key).
    ``scale``: the module's factor on ``q @ k^T`` (None: ``1/sqrt(hd)``), so the recorded rows
    are the attention the model computes.
    """
    scale = 1 / math.sqrt(q.shape[-1]) if scale is None else scale
    kt = k.float().transpose(-1, -2)
    if bias is None:
        return (q.float() @ kt).mul_(scale).softmax(dim=-1)
    return torch.baddbmm(bias, q.float(), kt, alpha=scale).softmax(dim=-1)


def mean_entropy(probs: torch.Tensor) -> torch.Tensor:
    """Mean over heads and rows of the entropy of attention rows (H, t, L) (0 log 0 = 0).

    ``p log(p + eps)`` rather than ``torch.special.entr``: 3x faster on CPU at these sizes.
    """
    return -(probs * torch.log(probs + 1e-10)).sum(-1).mean()


def mean_attention(q: torch.Tensor, k: torch.Tensor, q_pos: torch.Tensor, causal: bool,
                   chunk: int = 256, scale: float | None = None) -> torch.Tensor:
    """(L,) head-mean attention of all query rows (H, t, hd) to each key, averaged over the rows.

    Row chunks bound the memory to (H, chunk, L) however long the prefill (OFT: ~600 rows).
    """
    total = q.new_zeros(k.shape[-2], dtype=torch.float32)
    for start in range(0, q.shape[-2], chunk):
        rows = slice(start, start + chunk)
        bias = causal_bias(q_pos[rows], k.shape[-2]) if causal else None
        total += attention_probs(q[:, rows], k, bias, scale).mean(dim=0).sum(dim=0)
    return total / max(1, q.shape[-2])


# ---- JND-threshold reuse (policy "jnd_threshold") -------------------------------------------------


def feature_change(current: torch.Tensor, previous: torch.Tensor) -> torch.Tensor:
    """(N, D), (N, D) -> (N,) ``||f_t - f_{t-1}||`` per token, in float32."""
    return (current.float() - previous.float()).norm(dim=-1)


def jnd_slack(change: torch.Tensor, tolerance: torch.Tensor, margin: float, eps: float = 1e-12) -> torch.Tensor:
    """How far each token is inside its tolerance: ``(a*T - c) / (a*T + eps)``, clamped to >= -1.

    ``>= 0`` exactly when ``c <= a*T`` (a token AT its tolerance is inside: the JND is the largest
    change tolerated); 1 for an unchanged token that has some tolerance; -1 for a change of twice
    the tolerance or more.
    Relative, so the order does not depend on ``margin`` and a token with no tolerance
    (T = 0) is inside only if it did not change. Float64: at a large margin (a cap-only setting)
    ``1 - c / (a*T)`` sits near 1, where float32 would round neighbouring tokens into ties.
    """
    allowed = margin * tolerance.double()
    return ((allowed - change.double()) / (allowed + eps)).clamp(min=-1.0)


def threshold_key(change: torch.Tensor, tolerance: torch.Tensor, margin: float) -> torch.Tensor:
    """(N,) float64 order of ``jnd_threshold``, higher = reused first: ``jnd_slack`` for a finite margin.

    ``margin = inf`` (cap only: no threshold) orders by ``change / tolerance`` itself, ``-c / T``, so no
    rounding of ``1 - c / (a*T)`` ties neighbours; a token with no tolerance (T = 0) comes last (-inf).
    """
    if math.isinf(margin):
        ratio = change.double() / tolerance.double()
        return -torch.where(tolerance > 0, ratio, torch.full_like(ratio, math.inf))
    return jnd_slack(change, tolerance, margin)


def threshold_order(
    change: torch.Tensor,
    tolerance: torch.Tensor,
    margin: float,
    guard: torch.Tensor,
    cap: int | None = None,
) -> tuple[torch.Tensor, int]:
    """Tokens to reuse (most slack first) and how many are within tolerance before the guard.

    Reused: every token with ``change <= margin * tolerance``, minus ``guard``, at most ``cap``
    of them (those furthest inside their tolerance). Every controlled layer's reuse set is a
    prefix of the returned order, as for ``reuse_order``. ``margin = inf``: every token is within
    tolerance and the cap alone decides, by ``change / tolerance`` (``threshold_key``); ties go to
    the lower index.
    """
    if not margin > 0:  # NaN too
        raise ValueError(f"margin must be a finite number > 0 or inf, got {margin!r}")
    key = threshold_key(change, tolerance, margin)
    below = torch.arange(key.numel(), device=key.device) if math.isinf(margin) else torch.nonzero(key >= 0).flatten()
    allowed = set_difference(below, guard)
    k = allowed.numel() if cap is None else max(0, min(cap, allowed.numel()))
    return top_indices(key, k, among=allowed), int(below.numel())
