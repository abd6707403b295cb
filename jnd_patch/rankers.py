"""Score sources that order visual tokens for compression (higher = compress first).

Each ranker only orders tokens; candidate sets, budgets and hooks are shared.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from .errors import JNDPatchError
from .estimators import JNDEstimator


@dataclass
class RankInputs:
    features: torch.Tensor  # (N, D) projected visual tokens of this step
    similarity: torch.Tensor  # (N,) patch cosine to the previous frame
    estimator: JNDEstimator | None
    score_kind: str  # "rel" for KV reuse, "abs" for pruning
    generator: torch.Generator


def _jnd(x: RankInputs) -> torch.Tensor:
    return x.estimator.scores(x.features[None], kind=x.score_kind)[0].to(x.features.device)


def _random(x: RankInputs) -> torch.Tensor:
    return torch.rand(x.features.shape[0], generator=x.generator).to(x.features.device)


def _vla_cache(x: RankInputs) -> torch.Tensor:
    # VLA-Cache's own cue: most temporally stable first (not sequence order, NOTES 4e).
    return x.similarity.float()


RANKERS: dict[str, Callable[[RankInputs], torch.Tensor]] = {
    "jnd": _jnd,
    "random": _random,
    "vla_cache": _vla_cache,
}
NEEDS_ESTIMATOR = {"jnd"}


def check_ranker(name: str, estimator: JNDEstimator | None) -> None:
    if name not in RANKERS:
        raise JNDPatchError(f"unknown ranker {name!r}; use one of {sorted(RANKERS)}")
    if name in NEEDS_ESTIMATOR and estimator is None:
        raise JNDPatchError(
            f"ranker {name!r} needs an estimator: pass jnd_patch.load_estimator(path), "
            "or choose ranker='random' / 'vla_cache'"
        )


def rank(name: str, inputs: RankInputs) -> torch.Tensor:
    return RANKERS[name](inputs)
