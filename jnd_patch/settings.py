"""``PatchSettings``: every option of ``jnd_patch.apply``, typed and checked before any model is seen.

Checks common to all paradigms live here; a paradigm's own (its ratio range, which rankers
and options mean something under it) are its class methods (``jnd_patch.paradigms``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from .errors import SettingsError, check_bool, check_int, check_real, check_str, describe
from .layout import REFERENCE_DEPTH
from .paradigms import PARADIGMS, BudgetedPruning
from .rankers import RANKERS, Ranker

SCHEDULES = ("vla_cache", "uniform")
ALL_POLICIES = tuple(PARADIGMS)  # soft, strict_guarded, jnd_threshold, budgeted
_MARGIN_HINT = " (alpha: a token is reused when ||f_t - f_t-1|| <= alpha * ||G(f_t)||)"


@dataclass(frozen=True)
class PatchSettings:
    """Compression options. Layer indices are for a 32-layer backbone (scaled otherwise).

    KV reuse (``soft`` / ``strict_guarded``): ``layers``, ``schedule``, ``attn_layer``,
    ``guard_fraction``, ``growth``. Pruning (``budgeted``): ``prune_layer``,
    ``prune_first_step`` (prune by score alone when no previous step exists; Algorithm 2
    itself does not prune then). Both: ``tau``, ``k_stable`` / ``k_protect`` (per view; None =
    VLA-Cache's values for the backbone, ``paradigms.base.K_STABLE`` / ``K_PROTECT``, scaled with the view
    size; ``k_protect`` is K_a for pruning) and
    ``compress_views`` (view indices that may be compressed, e.g. ``(0,)`` = primary only;
    None = all). JND-threshold reuse (``jnd_threshold``): ``margin`` (alpha); ``ratio`` is its
    cap (at most ``ratio * N`` reused; 1 = no cap), the schedule and guard as for KV reuse.
    ``ranker``: a registered name (``jnd_patch.rankers.RANKERS``) or a ``Ranker`` instance of
    the caller's own. ``vla_pruner`` ranker: ``pruner_window`` steps of action attention smoothed with weight
    ``pruner_decay ** age``.
    """

    policy: str = "strict_guarded"
    ratio: float = 0.6
    ranker: str | Ranker = "jnd"
    schedule: str = "vla_cache"
    layers: tuple[int, ...] = (2, 6, 9, 11)
    attn_layer: int = 15
    prune_layer: int = 3
    prune_first_step: bool = False
    tau: float = 0.996
    k_stable: int | None = None
    k_protect: int | None = None
    guard_fraction: float = 0.1
    growth: float = 0.55
    compress_views: tuple[int, ...] | None = None
    seed: int = 0
    scale_layers: bool = True
    margin: float = 1.0
    pruner_window: int = 3
    pruner_decay: float = 0.8

    def __post_init__(self) -> None:
        """Every option typed and in range; numbers are stored as plain Python ints / floats."""
        put = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731
        check_str("policy", self.policy, ALL_POLICIES)
        paradigm = PARADIGMS[self.policy]
        put("ratio", paradigm.check_ratio(self.ratio))
        if not isinstance(self.ranker, Ranker):  # an instance is the user's own ranker
            check_str("ranker", self.ranker, tuple(RANKERS))
        paradigm.check_ranker_role(self.ranker_name, self.policy)
        put("margin", _positive_real("margin", self.margin, _MARGIN_HINT))
        paradigm.check_margin(self.margin, self.policy)
        put("pruner_window", check_int("pruner_window", self.pruner_window, 1,
                                       hint=" (control steps of action attention the vla_pruner ranker smooths)"))
        put("pruner_decay", check_real("pruner_decay", self.pruner_decay, 0.0, 1.0,
                                       hint=" (the vla_pruner ranker's weight per step of age)"))
        check_str("schedule", self.schedule, SCHEDULES)
        put("prune_first_step", check_bool("prune_first_step", self.prune_first_step))
        put("scale_layers", check_bool("scale_layers", self.scale_layers))
        put("layers", self._layer_indices("layers", self.layers))
        put("attn_layer", self._layer_indices("attn_layer", (self.attn_layer,))[0])
        put("prune_layer", self._layer_indices("prune_layer", (self.prune_layer,))[0])
        put("tau", check_real("tau", self.tau, -1.0, 1.0, hint=" (a cosine-similarity threshold)"))
        for name in ("k_stable", "k_protect"):
            value = getattr(self, name)
            if value is not None:
                put(name, check_int(name, value, 0, hint=" (tokens per 256-token view; None = the backbone's default)"))
        put("guard_fraction", check_real("guard_fraction", self.guard_fraction, 0.0, 1.0,
                                         hint=" (the fraction of visual tokens never reused)"))
        put("growth", check_real("growth", self.growth, 0.0, 1.0, hint=" (the damping of schedule increases)"))
        put("seed", check_int("seed", self.seed))
        if self.compress_views is not None:
            views = self._sequence("compress_views", self.compress_views)
            put("compress_views", tuple(sorted({check_int("compress_views", v, 0) for v in views})))
            if not self.compress_views:
                raise SettingsError("compress_views must name at least one view (or be None for all)")

    @staticmethod
    def _sequence(name: str, value: Any) -> tuple:
        """One value or a list / tuple of them -> a tuple (strings and sets are refused)."""
        if isinstance(value, (list, tuple)):
            return tuple(value)
        if isinstance(value, (str, bytes, set, frozenset, dict)):
            raise SettingsError(f"{name} must be an integer or a tuple of integers, got {describe(value)}")
        return (value,)

    def _layer_indices(self, name: str, value: Any) -> tuple[int, ...]:
        """Integer decoder-layer indices; with ``scale_layers`` they must be layers of the 32-layer reference."""
        values = self._sequence(name, value)
        if not values:
            raise SettingsError(f"{name} must name at least one controlled decoder layer")
        if not self.scale_layers:
            return tuple(check_int(name, v) for v in values)
        hint = (f" (with scale_layers=True indices are layers of the {REFERENCE_DEPTH}-layer reference, scaled to "
                "the model; pass scale_layers=False to give this model's own indices)")
        return tuple(check_int(name, v, 1, REFERENCE_DEPTH - 1, hint=hint) for v in values)

    @property
    def ranker_name(self) -> str:
        """The ranker's registered name (a user's instance: its class's ``name``)."""
        return self.ranker.name if isinstance(self.ranker, Ranker) else self.ranker

    @property
    def pruning(self) -> bool:
        return self.policy in BudgetedPruning.policies


def _positive_real(name: str, value: Any, hint: str) -> float:
    """A finite real number > 0 (``check_real`` has closed bounds only)."""
    try:
        v = None if isinstance(value, (bool, str, bytes)) else float(value)
    except (TypeError, ValueError):
        v = None  # not a number: check_real names the type
    if v is not None and not (math.isfinite(v) and v > 0):
        raise SettingsError(f"{name} must be a finite number > 0, got {value!r}{hint}")
    return check_real(name, value, hint=hint)


