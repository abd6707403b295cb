"""An estimator made ready for one patched model: checked against it, cut to the compressed views, on its device."""

from __future__ import annotations

import copy
from typing import Any

import torch

from ..errors import JNDPatchError
from ..layout import VisualLayout
from .model import JNDEstimator


def fit_estimator(estimator: Any, layout: VisualLayout, compress_views: tuple[int, ...] | None, hidden: int,
                  device: torch.device) -> JNDEstimator | None:
    """The estimator the patch scores with (None stays None; the paradigm and ranker say if they need one).

    An estimator of all the model's views is cut to ``compress_views`` (the patch scores the
    compressed views alone; the weights are shared); one on another device is copied there, so
    the caller's estimator stays put. Refused: another type, NaN / inf weights, another model's shape.
    """
    if estimator is None:
        return None
    if not isinstance(estimator, JNDEstimator):
        raise JNDPatchError(f"estimator must be a jnd_patch.JNDEstimator (from jnd_patch.load_estimator), got "
                            f"{type(estimator).__name__}")
    views, n_views = compress_views, layout.views
    trained = (estimator.config.training or {}).get("views_trained")
    if trained is not None and estimator.config.views == n_views:  # a view trained with --views left out
        untrained = sorted(set(range(n_views) if views is None else views) - set(trained))
        if untrained:
            raise JNDPatchError(f"the estimator was trained on view(s) {sorted(trained)} only (--views); view(s) "
                                f"{untrained} keep their random initial weights. Pass compress_views="
                                f"{tuple(sorted(trained))} or train those views too")
    if views is not None and len(views) < n_views and estimator.config.views == n_views and max(views) < n_views:
        estimator = estimator.select_views(views)
    bad = [name for name, p in estimator.named_parameters() if not bool(torch.isfinite(p).all())]
    if bad:
        raise JNDPatchError(f"estimator parameters hold NaN / inf ({', '.join(bad[:3])}"
                            f"{', ...' if len(bad) > 3 else ''}): its scores would be NaN; retrain it or load "
                            "an earlier checkpoint")
    config = estimator.config
    scored = n_views if views is None else len(views)
    problems = []
    if config.dim != hidden:
        problems.append(f"feature width {config.dim} != model hidden size {hidden}")
    if config.views != scored or config.grid != layout.grid:
        problems.append(f"{config.views} view(s) of grid {config.grid} != the {scored} compressed view(s) of "
                        f"grid {layout.grid} (model has {n_views}; an estimator of all its views "
                        "is cut down to compress_views)")
    if layout.backbone != "custom" and config.backbone not in (layout.backbone, "custom"):
        problems.append(f"trained for backbone {config.backbone!r}, model is {layout.backbone!r}")
    if problems:
        raise JNDPatchError("estimator does not fit this model: " + "; ".join(problems)
                            + ". Load an estimator trained for this checkpoint (or train one).")
    if next(estimator.parameters()).device != device:  # scores are computed next to the features
        estimator = copy.deepcopy(estimator).to(device)
    return estimator
