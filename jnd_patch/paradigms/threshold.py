"""JND-threshold reuse (``jnd_threshold``): stale-KV reuse of every token whose change since the previous
step is within the estimator's tolerance, ``||f_t - f_t-1|| <= margin * ||G(f_t)||``."""

from __future__ import annotations

import torch

from .. import selection as sel
from ..errors import JNDPatchError, SettingsError
from ..estimators import JNDEstimator
from ..rankers import RANKERS
from ..state import EpisodeState, StepPlan
from .base import StepInputs
from .reuse import StaleKVReuse, fill_reuse_plan


class JNDThresholdReuse(StaleKVReuse):
    """KV reuse whose count is decided by the estimator's tolerance, not a budget.

    ``ratio`` is a cap (at most ``ratio * N`` reused; 1 = no cap). The guard is
    ``strict_guarded``'s (the top ``floor(guard_fraction * n)`` of the previous step's
    text-to-vision attention, never shrunk: no exact budget needs the room); the layer
    schedule and the hooks are those of :class:`StaleKVReuse`.
    """

    policies = ("jnd_threshold",)
    ratio_closed = True
    ratio_hint = " (jnd_threshold: the most visual tokens reused; 1 = no cap)"

    @classmethod
    def check_ranker_role(cls, ranker_name: str, policy: str) -> None:
        if ranker_name != "jnd":
            raise SettingsError(f"ranker {ranker_name!r} has no role under policy 'jnd_threshold': the estimator's "
                                "tolerance decides which tokens are reused; leave ranker='jnd' (the default)")

    @classmethod
    def check_margin(cls, margin: float, policy: str) -> None:
        """Every positive margin means something here."""

    @classmethod
    def check_estimator(cls, estimator: JNDEstimator | None) -> None:
        if estimator is None:
            raise SettingsError("policy 'jnd_threshold' needs an estimator: a token is reused when its change since "
                                "the previous step is within margin * ||G(f)||, the estimator's tolerance; pass "
                                "jnd_patch.load_estimator(path), or choose policy='strict_guarded' with another "
                                f"ranker ({', '.join(repr(r) for r in RANKERS if r != 'jnd')})")

    def start_plan(self, plan: StepPlan, features: torch.Tensor) -> None:
        super().start_plan(plan, features)
        plan.record.features = features.detach()  # the next step measures its change against these

    def has_history(self, state: EpisodeState) -> bool:
        return state.prev_features is not None and super().has_history(state)

    def tolerance(self, features: torch.Tensor) -> torch.Tensor:
        """(n,) the estimator's absolute score ``||G(f)||`` per token, finite or refused."""
        tol = self.estimator.scores(features[None], kind="abs")[0].to(features.device).float()
        bad = int((~torch.isfinite(tol)).sum())
        if bad:
            raise JNDPatchError(f"the estimator gave NaN / inf tolerances for {bad} of {tol.numel()} visual tokens "
                                "(estimator weights or features overflow?)")
        return tol

    def select(self, plan: StepPlan, step: StepInputs, state: EpisodeState) -> None:
        """Reuse the tokens whose change is within ``margin`` x tolerance, minus the guard."""
        resolved, settings, report = self.resolved, self.settings, step.report
        idx, device = resolved.compress_idx, step.features.device
        current = step.features[idx]
        change = sel.feature_change(current, state.prev_features.to(device)[idx])
        tolerance = self.tolerance(current)
        attention = state.prev_attention.float().to(device)[idx]
        guard = sel.top_indices(attention, sel.guard_size(idx.numel(), 0, settings.guard_fraction))
        order, n_below = sel.threshold_order(change, tolerance, settings.margin, guard, cap=resolved.budget)
        order = idx[order]
        counts = sel.layer_counts(order.numel(), self.layer_weights(state))
        reuse = {i: order[:k] for i, k in zip(resolved.layers, counts, strict=True)}
        scores = torch.full((self.layout.num_visual,), float("-inf"), device=device)
        scores[idx] = sel.jnd_slack(change, tolerance, settings.margin).float()
        report.reused = {i: int(r.numel()) for i, r in reuse.items()}
        report.candidates, report.fallback = n_below, 0
        report.selected, report.scores = reuse[resolved.layers[-1]], scores
        report.guard, report.protected = torch.cat([resolved.blocked_idx, idx[guard]]), idx[:0]
        fill_reuse_plan(plan, reuse)

    def commit(self, plan: StepPlan, state: EpisodeState) -> None:
        super().commit(plan, state)
        if plan.record.new_kv and plan.record.features is not None:
            state.prev_features = plan.record.features
