"""The Action-JND training objective (paper eqs. 6-8): ``lambda_act * D_act - lambda_mag * M``.

The VLA stays frozen and its code untouched: a forward hook on ``vla.projector`` replaces
the projected visual tokens F by F + G(F) in the perturbed branch. One clean pass records F,
the estimator runs once on it, and each trained view gets its own perturbed pass in which
only that view's tokens move and the other view stays clean (dual-view OFT, as the paper
trains its primary and wrist estimators). The per-view losses are summed; as the views'
parameters are independent, this is exactly training each view on its own loss.

**Discrete D_act (OpenVLA).** KL(P_clean || P_perturbed) at the 7 action positions,
teacher-forced on the clean greedy action tokens, averaged over the 7 positions. The
distribution is over the **256 action bins** (ids 31744..31999, renormalised), not the whole
vocabulary: eq. 6 preserves P(a | F, l), the distribution over actions, and an action is one
of the 256 bins. For a well fine-tuned checkpoint the two choices agree (almost all mass sits
on the bins, so the non-action part of the full-vocabulary KL vanishes); where they differ
(a random or weakly fine-tuned model spreads its mass over 32k text tokens) the full-vocabulary
KL mostly measures churn among text tokens that never become an action, and would let the
estimator trade action fidelity for it. ``support="vocab"`` gives the full-vocabulary KL for
comparison.

**Continuous D_act (OFT).** Weighted L1 between the clean and perturbed action chunks (B, T,
7): ``lambda_p * |dp|_1 + lambda_r * |dr|_1 + lambda_g * |dg|`` per chunk step (translation =
dims 0-2, rotation = 3-5, gripper = 6), averaged over the chunk steps.

**M.** Mean over the perturbed tokens of the L2 norm of their perturbation (eq. 8).
"""

from __future__ import annotations

import inspect
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from ..cli import flag
from ..errors import JNDPatchError
from ..estimators.model import JNDEstimator, token_scores
from ..families.openvla import ACTION_DIM, ACTION_TOKEN_END, ACTION_TOKEN_START, with_empty_token

SUPPORTS = ("bins", "vocab")
PERTURBATIONS = ("direct", "noise")


@dataclass(frozen=True)
class Objective:
    """Loss weights. ``lambda_mag`` holds one value per estimator view (one value is broadcast)."""

    lambda_act: float = field(default=1.0, metadata=flag(type=float, help="weight of D_act"))
    lambda_mag: tuple[float, ...] = field(default=(0.01,), metadata=flag(
        nargs="+", type=float, help="one value, or one per view (primary first); default 0.01 (OpenVLA) / "
        "3e-4 5e-4 (OFT)"))
    support: str = field(default="bins", metadata=flag(
        choices=SUPPORTS, help="OpenVLA KL over the 256 action bins or the whole vocabulary"))
    lambda_p: float = field(default=1.0, metadata=flag(type=float, help="OFT translation weight"))
    lambda_r: float = field(default=1.0, metadata=flag(type=float, help="OFT rotation weight"))
    lambda_g: float = field(default=1.0, metadata=flag(type=float, help="OFT gripper weight"))
    # "direct": G(f) is the perturbation (the paper). "noise": G(f) scales fresh Gaussian noise, so the
    # tolerance must hold in every direction, as it must for stale K/V or pruning, which change a token
    # arbitrarily; with "direct" the estimator can grow ||G|| along directions the action ignores.
    perturbation: str = field(default="direct", metadata=flag(
        choices=PERTURBATIONS, help="direct: G(f) is the perturbation (paper); noise: G(f) * N(0, 1)"))

    def __post_init__(self) -> None:
        mag = self.lambda_mag
        mag = (float(mag),) if isinstance(mag, (int, float)) else tuple(float(m) for m in mag)
        object.__setattr__(self, "lambda_mag", mag)
        if not mag or min(mag) < 0 or self.lambda_act < 0:
            raise JNDPatchError(f"lambda_act and lambda_mag must be >= 0, got {self.lambda_act}, {mag}")
        if min(self.lambda_p, self.lambda_r, self.lambda_g) < 0:
            raise JNDPatchError("lambda_p, lambda_r and lambda_g must be >= 0")
        if self.support not in SUPPORTS:
            raise JNDPatchError(f"unknown KL support {self.support!r}; use one of {SUPPORTS}")
        if self.perturbation not in PERTURBATIONS:
            raise JNDPatchError(f"unknown perturbation {self.perturbation!r}; use one of {PERTURBATIONS}")

    def lambda_mag_for(self, view: int, views: int) -> float:
        if len(self.lambda_mag) == 1:
            return self.lambda_mag[0]
        if len(self.lambda_mag) != views:
            raise JNDPatchError(
                f"lambda_mag has {len(self.lambda_mag)} values for an estimator of {views} views; "
                "give one value, or one per view (primary first)"
            )
        return self.lambda_mag[view]

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class PolicyInputs:
    """One observation as the VLA takes it (batch size 1)."""

    input_ids: torch.Tensor  # (1, L) prompt ids (BOS first)
    pixel_values: torch.Tensor  # (1, 6 * views, 224, 224), processor-normalised
    proprio: torch.Tensor | None = None  # (1, P) as the model takes it (continuous policies)


@dataclass
class LossTerms:
    """One observation's loss and what to log; ``d_act`` / ``magnitude`` are per trained view."""

    loss: torch.Tensor
    d_act: dict[int, float]
    magnitude: dict[int, float]
    score_abs: float
    score_rel: float


def is_continuous(vla: nn.Module) -> bool:
    """Parallel-decoding policies that regress chunks expose ``action_chunk(ids, pixels, proprio)``."""
    return callable(getattr(vla, "action_chunk", None))


def discrete_action_kl(clean_logits: torch.Tensor, perturbed_logits: torch.Tensor,
                       support: str = "bins") -> torch.Tensor:
    """KL(P_clean || P_perturbed) of (..., 7, vocab) logits, mean over positions (see module doc)."""
    if support not in SUPPORTS:
        raise JNDPatchError(f"unknown KL support {support!r}; use one of {SUPPORTS}")
    if support == "bins":
        if clean_logits.shape[-1] < ACTION_TOKEN_END:
            raise JNDPatchError(
                f"logits have {clean_logits.shape[-1]} entries, fewer than the action-token ids "
                f"{ACTION_TOKEN_START}..{ACTION_TOKEN_END - 1}; is this an OpenVLA-style policy?"
            )
        clean_logits = clean_logits[..., ACTION_TOKEN_START:ACTION_TOKEN_END]
        perturbed_logits = perturbed_logits[..., ACTION_TOKEN_START:ACTION_TOKEN_END]
    log_p = F.log_softmax(clean_logits.float(), dim=-1)
    log_q = F.log_softmax(perturbed_logits.float(), dim=-1)
    kl = (log_p.exp() * (log_p - log_q)).sum(-1)
    return kl.mean()


def continuous_action_l1(clean: torch.Tensor, perturbed: torch.Tensor, lambda_p: float = 1.0,
                         lambda_r: float = 1.0, lambda_g: float = 1.0) -> torch.Tensor:
    """Eq. 7 on (..., T, 7) action chunks, mean over the chunk steps."""
    if clean.shape != perturbed.shape or clean.shape[-1] != ACTION_DIM:
        raise JNDPatchError(
            f"action chunks must both be (..., T, {ACTION_DIM}), got {tuple(clean.shape)} and "
            f"{tuple(perturbed.shape)}"
        )
    d = (clean.float() - perturbed.float()).abs()
    per_step = lambda_p * d[..., :3].sum(-1) + lambda_r * d[..., 3:6].sum(-1) + lambda_g * d[..., 6]
    return per_step.mean()


def magnitude(delta: torch.Tensor) -> torch.Tensor:
    """M (eq. 8): mean over tokens of the perturbation's L2 norm."""
    return delta.float().norm(dim=-1).mean()


@contextmanager
def projector_hook(vla: nn.Module, add: torch.Tensor | None = None,
                   record: list[torch.Tensor] | None = None) -> Iterator[None]:
    """While active, ``vla.projector`` returns ``F + add`` (if given) and appends F to ``record``."""
    projector = getattr(vla, "projector", None)
    if not isinstance(projector, nn.Module):
        raise JNDPatchError(
            f"{type(vla).__name__} has no .projector module; Action-JND training perturbs the "
            "projected visual tokens at the projector output (OpenVLA-style VLAs)"
        )

    def hook(module: nn.Module, args: tuple, output: torch.Tensor) -> torch.Tensor | None:
        if record is not None:
            record.append(output.detach())
        if add is None:
            return None
        if output.shape[-2:] != add.shape[-2:]:
            raise JNDPatchError(
                f"projector output {tuple(output.shape)} does not match the estimator's tokens "
                f"{tuple(add.shape)}; the estimator's views, grid and dim must match the model"
            )
        return output + add.to(output.dtype)

    handle = projector.register_forward_hook(hook)
    try:
        yield
    finally:
        handle.remove()


def greedy_action_tokens(vla: nn.Module, input_ids: torch.Tensor, pixel_values: torch.Tensor) -> torch.Tensor:
    """The clean greedy action tokens (1, 7), as ``predict_action`` decodes them."""
    if hasattr(vla, "predict_action_tokens"):
        return vla.predict_action_tokens(input_ids, pixel_values)[0][None]
    out = vla.generate(input_ids=input_ids, attention_mask=torch.ones_like(input_ids), pixel_values=pixel_values,
                       max_new_tokens=ACTION_DIM, do_sample=False)
    return out[:, -ACTION_DIM:]


class ActionResponse:
    """The clean response of one observation, and its responses to perturbed visual tokens.

    ``run_clean`` first (records the projected tokens in ``features``), then any number of
    ``run_perturbed(add)`` + ``distance`` (D_act of the objective).
    """

    def __init__(self, vla: nn.Module, inputs: PolicyInputs) -> None:
        self.vla, self.inputs = vla, inputs
        self.continuous = is_continuous(vla)
        if self.continuous and inputs.proprio is None:
            raise JNDPatchError(
                f"{type(vla).__name__} regresses action chunks from proprio; the observation has none "
                "(collect shards with proprio, or read the HDF5 demos' ee/gripper states)"
            )
        self.features: torch.Tensor | None = None
        self.clean: torch.Tensor | None = None
        self._teacher_ids: torch.Tensor | None = None
        self._keeps_logits = "logits_to_keep" in inspect.signature(vla.forward).parameters

    def _run(self) -> torch.Tensor:
        x = self.inputs
        if self.continuous:
            return self.vla.action_chunk(x.input_ids, x.pixel_values, x.proprio)
        ids = self._teacher_ids
        keep = {"logits_to_keep": ACTION_DIM} if self._keeps_logits else {}  # the stand-ins skip the other rows
        return self.vla(input_ids=ids, attention_mask=torch.ones_like(ids), pixel_values=x.pixel_values, **keep
                        ).logits[:, -ACTION_DIM:]

    @torch.no_grad()
    def run_clean(self) -> None:
        if not self.continuous:
            ids = with_empty_token(self.inputs.input_ids)
            tokens = greedy_action_tokens(self.vla, ids, self.inputs.pixel_values)
            self._teacher_ids = torch.cat([ids, tokens[:, :-1].to(ids)], dim=1)
        record: list[torch.Tensor] = []
        with projector_hook(self.vla, record=record):
            self.clean = self._run()
        if not record:
            raise JNDPatchError(f"{type(self.vla).__name__}.projector was not called by the clean forward")
        self.features = record[-1]

    def run_perturbed(self, add: torch.Tensor) -> torch.Tensor:
        with projector_hook(self.vla, add=add):
            return self._run()

    def distance(self, perturbed: torch.Tensor, objective: Objective) -> torch.Tensor:
        if self.continuous:
            return continuous_action_l1(self.clean, perturbed, objective.lambda_p, objective.lambda_r,
                                        objective.lambda_g)
        return discrete_action_kl(self.clean, perturbed, objective.support)


def view_mask(estimator: JNDEstimator, view: int, like: torch.Tensor) -> torch.Tensor:
    """(1, N, 1) mask that keeps only ``view``'s tokens (the other views stay clean)."""
    cfg = estimator.config
    mask = torch.zeros(1, cfg.num_tokens, 1, dtype=like.dtype, device=like.device)
    mask[:, view * cfg.tokens_per_view:(view + 1) * cfg.tokens_per_view] = 1
    return mask


def jnd_loss(vla: nn.Module, estimator: nn.Module, inputs: PolicyInputs, objective: Objective,
             views: Sequence[int] | None = None, config_of: JNDEstimator | None = None) -> LossTerms:
    """Eq. 8 for one observation, summed over the trained ``views`` (default: all).

    ``estimator`` may be a wrapper (DDP) around a :class:`JNDEstimator`; pass the bare one as
    ``config_of`` then. Gradients reach only the estimator: the VLA's own parameters are used
    read-only (freeze them with ``requires_grad_(False)``).
    """
    bare = config_of if config_of is not None else estimator
    cfg = bare.config
    views = tuple(range(cfg.views)) if views is None else tuple(views)
    if not views or not all(0 <= v < cfg.views for v in views):
        raise JNDPatchError(f"views {views} must be indices of the estimator's {cfg.views} view(s)")
    resp = ActionResponse(vla, inputs)
    resp.run_clean()
    feats = resp.features.float()
    if feats.dim() != 3 or feats.shape[1:] != (cfg.num_tokens, cfg.dim):
        raise JNDPatchError(
            f"projected visual tokens are {tuple(feats.shape)}, the estimator expects "
            f"(B, {cfg.num_tokens}, {cfg.dim}); train an estimator with this model's views, grid and width"
        )
    param = next(bare.parameters())
    feats = feats.to(param.device)
    delta = estimator(feats)  # one estimator forward per observation (one DDP forward per backward)
    # E||delta * eps|| ~ ||delta|| for eps ~ N(0, 1): the magnitude term and the scores stay ||delta||
    applied = delta * torch.randn_like(delta) if objective.perturbation == "noise" else delta
    loss = delta.new_zeros(())
    d_act, mags = {}, {}
    for v in views:
        mask = view_mask(bare, v, delta)
        perturbed = resp.run_perturbed((applied * mask).to(resp.features.device))
        d = resp.distance(perturbed, objective)
        lo, hi = v * cfg.tokens_per_view, (v + 1) * cfg.tokens_per_view
        m = magnitude(delta[:, lo:hi])
        loss = loss + objective.lambda_act * d.to(loss.device) - objective.lambda_mag_for(v, cfg.views) * m
        d_act[v], mags[v] = float(d.detach()), float(m.detach())
    with torch.no_grad():
        score_abs = float(token_scores(delta, feats, "abs").mean())
        score_rel = float(token_scores(delta, feats, "rel").mean())
    return LossTerms(loss=loss, d_act=d_act, magnitude=mags, score_abs=score_abs, score_rel=score_rel)


__all__ = [
    "ACTION_TOKEN_END",
    "ActionResponse",
    "ACTION_TOKEN_START",
    "LossTerms",
    "Objective",
    "PolicyInputs",
    "continuous_action_l1",
    "discrete_action_kl",
    "greedy_action_tokens",
    "is_continuous",
    "jnd_loss",
    "magnitude",
    "projector_hook",
]
