"""Estimator files: a ``save_pretrained`` directory, or one ``.safetensors`` file.

Two layouts, both safetensors (never pickle), both rebuilt from their config and checked
tensor by tensor against it:

* the hub layout of :class:`JNDEstimator` (``save_pretrained`` / ``from_pretrained`` /
  ``push_to_hub``): ``model.safetensors`` + ``config.json`` in a directory or hub repo;
* the single-file layout of :func:`save_estimator` (checkpoints of ``jnd_patch.training``,
  and every estimator file written before the hub layout): the config as JSON in the file's
  metadata under ``jnd_patch.config``, tagged ``jnd_patch.format = "1"``.
"""

from __future__ import annotations

import os

import safetensors.torch
import torch

from ..errors import EstimatorFileError
from .model import CONFIG_NAME, WEIGHTS_NAME, EstimatorConfig, JNDEstimator, check_weights, read_tensors

FORMAT_KEY = "jnd_patch.format"  # the estimator file's own key (observation shards and optimiser states use others)
CONFIG_KEY = "jnd_patch.config"
FORMAT_VERSION = "1"


def save_estimator(estimator: JNDEstimator, path: str | os.PathLike, *, config: EstimatorConfig | None = None) -> None:
    """Write weights and config (architecture, backbone, training provenance) to one ``path``.

    ``config`` stores another config than the estimator's own (same architecture; e.g. a checkpoint's
    provenance) without touching the estimator.
    """
    config = estimator.config if config is None else config
    if config.num_tokens != estimator.config.num_tokens or config.dim != estimator.config.dim:
        raise EstimatorFileError(f"save_estimator: config {config} does not describe this estimator")
    tensors = {k: v.detach().to("cpu").contiguous() for k, v in estimator.state_dict().items()}
    meta = {FORMAT_KEY: FORMAT_VERSION, CONFIG_KEY: config.to_json()}
    safetensors.torch.save_file(tensors, os.fspath(path), metadata=meta)


def load_estimator(path: str | os.PathLike, device: str | torch.device = "cpu") -> JNDEstimator:
    """An estimator file of :func:`save_estimator` or a ``save_pretrained`` directory; anything else is rejected.

    Hub repos: ``JNDEstimator.from_pretrained("org/name")``.
    """
    try:
        path = os.fspath(path)
    except TypeError:
        raise EstimatorFileError(f"estimator path must be a str or os.PathLike, got {type(path).__name__}") from None
    if os.path.isdir(path):
        if not os.path.isfile(os.path.join(path, CONFIG_NAME)):
            raise EstimatorFileError(f"estimator path {path!r} is a directory without {CONFIG_NAME} and "
                                     f"{WEIGHTS_NAME} (JNDEstimator.save_pretrained); pass the .safetensors file in it")
        return JNDEstimator.from_pretrained(path).to(device).eval()
    if not os.path.isfile(path):
        raise EstimatorFileError(f"estimator file {path!r} does not exist")
    try:
        with safetensors.safe_open(path, framework="pt") as f:
            meta = f.metadata() or {}
    except (safetensors.SafetensorError, OSError, ValueError) as exc:
        raise EstimatorFileError(
            f"{path!r} is not a readable safetensors file ({exc}); estimators are saved with "
            "jnd_patch.save_estimator"
        ) from exc
    if meta.get(FORMAT_KEY) != FORMAT_VERSION or CONFIG_KEY not in meta:
        raise EstimatorFileError(
            f"{path!r} is a safetensors file but not a jnd-patch estimator (metadata lacks "
            f"{FORMAT_KEY}={FORMAT_VERSION} and {CONFIG_KEY}); save it with jnd_patch.save_estimator"
        )
    try:
        config = EstimatorConfig.from_json(meta[CONFIG_KEY])
    except (ValueError, TypeError) as exc:
        raise EstimatorFileError(f"{path!r}: invalid estimator config in metadata: {exc}") from exc
    model = JNDEstimator(config)
    check_weights(path, model, read_tensors(path))
    safetensors.torch.load_model(model, path, strict=True)
    return model.to(device).eval()
