"""The Action-JND estimator G: projected visual tokens -> bounded per-token perturbation.

Architecture (paper Fig. 3, section IV-B): LayerNorm over the tokens, reshape to the
token grid, 3x3 conv D->C (C = D / r), ``n_spatial`` 3x3 residual blocks, ``n_mixing``
1x1 channel-mixing residual blocks, 1x1 conv C->D, ``bound * tanh``. A dual-view model
holds one independent estimator per camera view; their outputs are concatenated.

An estimator is hub-ready (``huggingface_hub.PyTorchModelHubMixin``): ``save_pretrained(dir)``
writes ``model.safetensors`` + ``config.json``, ``from_pretrained(dir or "org/name")`` reads
them back (safetensors only, never pickle; every tensor must match the config exactly, and be
finite), ``push_to_hub`` uploads. ``jnd_patch.load_estimator`` also reads the single-file format.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import safetensors
import safetensors.torch
import torch
from huggingface_hub import PyTorchModelHubMixin, hf_hub_download
from torch import nn

from ..errors import EstimatorFileError, SettingsError, check_int, check_real, check_str, describe

SCORE_KINDS = ("abs", "rel")
WEIGHTS_NAME = "model.safetensors"  # save_pretrained's file names (huggingface_hub's constants)
CONFIG_NAME = "config.json"


class FrozenDict(dict):
    """A read-only, hashable dict: the provenance of a frozen config cannot change behind its back.

    Still a ``dict`` (JSON, ``dataclasses.asdict`` and ``==`` work as before); nested dicts are
    frozen too and lists become tuples.
    """

    def _readonly(self, *args: Any, **kwargs: Any) -> None:
        raise TypeError("EstimatorConfig.training is read-only; build a new config with dataclasses.replace")

    __setitem__ = __delitem__ = update = pop = popitem = clear = setdefault = __ior__ = _readonly

    def __hash__(self) -> int:  # type: ignore[override]
        return hash(json.dumps(self, sort_keys=True, default=repr))

    def __reduce__(self) -> tuple:
        return (type(self), (dict(self),))


def _freeze(value: Any) -> Any:
    """Deep, immutable copy of JSON-like provenance (the caller's dict is never aliased)."""
    if isinstance(value, Mapping):
        return FrozenDict({k: _freeze(v) for k, v in value.items()})
    if isinstance(value, (list, tuple)):
        return tuple(_freeze(v) for v in value)
    return value


@dataclass(frozen=True)
class EstimatorConfig:
    """Everything needed to rebuild an estimator; stored verbatim in the file metadata."""

    dim: int
    grid: tuple[int, int] = (16, 16)
    views: int = 1
    reduction: int = 16
    n_spatial: int = 2
    n_mixing: int = 2
    bound: float = 1.0
    backbone: str = "openvla"
    # Free-form provenance (training lambdas, data, steps); never affects the architecture. Read-only.
    training: Mapping[str, Any] = field(default_factory=FrozenDict)

    def __post_init__(self) -> None:
        """Types and ranges of every field (a config read from a file may hold anything JSON can)."""
        dim = check_int("EstimatorConfig.dim", self.dim, 1)
        grid = self.grid
        if isinstance(grid, (str, bytes)) or not hasattr(grid, "__len__") or len(grid) != 2:
            raise SettingsError(f"EstimatorConfig.grid must be two integers (rows, cols), got {describe(grid)}")
        grid = tuple(check_int("EstimatorConfig.grid", g, 1) for g in grid)
        views = check_int("EstimatorConfig.views", self.views, 1)
        reduction = check_int("EstimatorConfig.reduction", self.reduction, 1)
        if dim % reduction:
            raise SettingsError(f"EstimatorConfig: dim={dim} must be divisible by reduction={reduction}")
        n_spatial = check_int("EstimatorConfig.n_spatial", self.n_spatial, 0)
        n_mixing = check_int("EstimatorConfig.n_mixing", self.n_mixing, 0)
        bound = check_real("EstimatorConfig.bound", self.bound, 0.0, hint=" (must be > 0)")
        if bound <= 0:
            raise SettingsError(f"EstimatorConfig.bound must be > 0, got {self.bound!r}")
        check_str("EstimatorConfig.backbone", self.backbone)
        if not isinstance(self.training, dict):
            raise SettingsError(f"EstimatorConfig.training must be a dict (provenance), got {describe(self.training)}")
        for name, value in (("dim", dim), ("grid", grid), ("views", views), ("reduction", reduction),
                            ("n_spatial", n_spatial), ("n_mixing", n_mixing), ("bound", bound),
                            ("training", _freeze(self.training))):
            object.__setattr__(self, name, value)

    @property
    def tokens_per_view(self) -> int:
        return self.grid[0] * self.grid[1]

    @property
    def num_tokens(self) -> int:
        return self.views * self.tokens_per_view

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> EstimatorConfig:
        return cls.from_dict(json.loads(text))

    @classmethod
    def from_dict(cls, raw: Any) -> EstimatorConfig:
        """Strict: unknown keys are refused (a config from a newer or foreign file is not guessed at)."""
        if not isinstance(raw, dict):
            raise SettingsError(f"estimator config must be a JSON object, got {type(raw).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(raw) - names
        if unknown:
            raise ValueError(f"unknown estimator config keys {sorted(unknown)}")
        return cls(**raw)


class _SpatialBlock(nn.Module):
    def __init__(self, c: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c, c, 3, padding=1)
        self.conv2 = nn.Conv2d(c, c, 3, padding=1)
        self.act = nn.GELU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv2(self.act(self.conv1(x)))


class _MixingBlock(nn.Module):
    def __init__(self, c: int) -> None:
        super().__init__()
        self.fc1 = nn.Conv2d(c, 2 * c, 1)
        self.fc2 = nn.Conv2d(2 * c, c, 1)
        self.act = nn.GELU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.fc2(self.act(self.fc1(x)))


class ViewEstimator(nn.Module):
    """One camera view: (B, H*W, D) tokens -> (B, H*W, D) perturbation in [-bound, bound]."""

    def __init__(self, cfg: EstimatorConfig) -> None:
        super().__init__()
        c = cfg.dim // cfg.reduction
        self.grid = cfg.grid
        self.bound = cfg.bound
        self.norm = nn.LayerNorm(cfg.dim)
        self.stem = nn.Conv2d(cfg.dim, c, 3, padding=1)
        self.spatial = nn.Sequential(*[_SpatialBlock(c) for _ in range(cfg.n_spatial)])
        self.mixing = nn.Sequential(*[_MixingBlock(c) for _ in range(cfg.n_mixing)])
        self.head = nn.Conv2d(c, cfg.dim, 1)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        b, n, d = tokens.shape
        h, w = self.grid
        x = self.norm(tokens).transpose(1, 2).reshape(b, d, h, w)
        x = self.head(self.mixing(self.spatial(self.stem(x))))
        return self.bound * torch.tanh(x.reshape(b, d, n).transpose(1, 2))


class JNDEstimator(nn.Module, PyTorchModelHubMixin, library_name="jnd-patch", tags=["jnd-patch", "action-jnd"]):
    """Action-JND estimator for a single- or multi-view VLA (one ``ViewEstimator`` per view).

    ``config`` may be a plain dict (``from_pretrained`` passes ``config.json`` as one).
    """

    def __init__(self, config: EstimatorConfig | dict) -> None:
        super().__init__()
        if not isinstance(config, EstimatorConfig):
            config = EstimatorConfig.from_dict(config)
        self.config = config
        self.views = nn.ModuleList([ViewEstimator(config) for _ in range(config.views)])

    # ---- huggingface_hub: save_pretrained / from_pretrained / push_to_hub -----------------------
    def _save_pretrained(self, save_directory: Path) -> None:
        """``model.safetensors`` + ``config.json`` of the *current* config (the mixin's copy may be stale)."""
        safetensors.torch.save_model(self, os.fspath(Path(save_directory) / WEIGHTS_NAME))
        cfg = dataclasses.asdict(self.config)
        (Path(save_directory) / CONFIG_NAME).write_text(json.dumps(cfg, sort_keys=True, indent=2))

    @classmethod
    def _from_pretrained(cls, *, model_id: str, revision: str | None = None, cache_dir: str | Path | None = None,
                         force_download: bool = False, local_files_only: bool = False,
                         token: str | bool | None = None, map_location: str = "cpu", strict: bool = True,
                         **kwargs: Any) -> JNDEstimator:
        """Safetensors only (no pickle fallback), checked like the single-file format, then ``load_model``."""
        hub = {k: kwargs.pop(k) for k in ("proxies", "resume_download") if k in kwargs}  # huggingface_hub < 1.0
        if "config" not in kwargs:
            raise EstimatorFileError(f"{model_id!r} has no {CONFIG_NAME}; it was not written by save_pretrained")
        try:
            model = cls(**kwargs)
        except (SettingsError, ValueError, TypeError) as exc:
            raise EstimatorFileError(f"{model_id!r}: invalid estimator config in {CONFIG_NAME}: {exc}") from exc
        if os.path.isdir(model_id):
            path = os.path.join(model_id, WEIGHTS_NAME)
            if not os.path.isfile(path):
                raise EstimatorFileError(f"{model_id!r} holds no {WEIGHTS_NAME} (save it with save_pretrained)")
        else:
            hub = {k: v for k, v in hub.items() if v is not None}
            path = hf_hub_download(repo_id=model_id, filename=WEIGHTS_NAME, revision=revision, cache_dir=cache_dir,
                                   force_download=force_download, token=token, local_files_only=local_files_only,
                                   **hub)
        check_weights(path, model, read_tensors(path))
        safetensors.torch.load_model(model, path, strict=strict, device=str(map_location))
        return model.eval()

    def select_views(self, views: Sequence[int]) -> JNDEstimator:
        """The estimator of ``views`` only, sharing their weights (``apply`` with ``compress_views``
        scores the compressed views alone, so a multi-view estimator is cut down to them)."""
        views = tuple(views)
        if not views or any(not 0 <= v < self.config.views for v in views) or len(set(views)) != len(views):
            raise ValueError(f"views {views} must be distinct indices in 0..{self.config.views - 1}")
        if views == tuple(range(self.config.views)):
            return self
        with torch.device("meta"):  # no weights drawn (nor the global RNG advanced) for views replaced next
            out = JNDEstimator(dataclasses.replace(self.config, views=len(views)))
        out.views = nn.ModuleList([self.views[v] for v in views])
        out.training = self.training
        return out

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """Predicted perturbation for ``tokens`` of shape (B, views * H * W, D)."""
        cfg = self.config
        if tokens.dim() != 3 or tokens.shape[1:] != (cfg.num_tokens, cfg.dim):
            raise ValueError(
                f"JNDEstimator expects tokens of shape (B, {cfg.num_tokens}, {cfg.dim}), "
                f"got {tuple(tokens.shape)}"
            )
        chunks = tokens.split(cfg.tokens_per_view, dim=1)
        return torch.cat([g(x) for g, x in zip(self.views, chunks, strict=True)], dim=1)

    @torch.no_grad()
    def scores(self, tokens: torch.Tensor, kind: str = "rel", eps: float = 1e-6) -> torch.Tensor:
        """Per-token action tolerance (eq. 9): ``abs`` = ||delta||, ``rel`` = ||delta|| / (||f|| + eps)."""
        if kind not in SCORE_KINDS:
            raise ValueError(f"unknown score kind {kind!r}; use one of {SCORE_KINDS}")
        param = next(self.parameters())
        x = tokens.to(device=param.device, dtype=param.dtype)
        return token_scores(self(x), x, kind, eps)


def token_scores(delta: torch.Tensor, tokens: torch.Tensor, kind: str, eps: float = 1e-6) -> torch.Tensor:
    """Eq. 9 on plain tensors (..., N, D) -> (..., N)."""
    mag = delta.norm(dim=-1)
    if kind == "abs":
        return mag
    return mag / (tokens.norm(dim=-1) + eps)


def read_tensors(path: str) -> dict[str, torch.Tensor]:
    """Every tensor of a safetensors file; an unreadable file is an ``EstimatorFileError``."""
    try:
        with safetensors.safe_open(path, framework="pt") as f:
            return {k: f.get_tensor(k) for k in f.keys()}
    except (safetensors.SafetensorError, OSError, ValueError) as exc:
        raise EstimatorFileError(
            f"{path!r} is not a readable safetensors file ({exc}); estimators are saved with "
            "jnd_patch.save_estimator or JNDEstimator.save_pretrained"
        ) from exc


def check_weights(path: str, model: JNDEstimator, tensors: dict[str, torch.Tensor]) -> None:
    """The stored tensors match the declared architecture exactly, are floating point and finite.

    NaN weights would give all-NaN scores and a silent fallback order, so they are refused here.
    """
    expected = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in tensors.items()}
    if expected != got:
        missing = sorted(set(expected) - set(got))
        extra = sorted(set(got) - set(expected))
        wrong = sorted(k for k in set(expected) & set(got) if expected[k] != got[k])
        raise EstimatorFileError(
            f"{path!r}: tensors do not match the config it declares "
            f"(missing={missing[:3]}, unexpected={extra[:3]}, wrong shape={wrong[:3]})"
        )
    for name, t in sorted(tensors.items()):
        if not t.is_floating_point():
            raise EstimatorFileError(f"{path!r}: tensor {name!r} has dtype {t.dtype}; estimator weights are "
                                     "floating point (re-save it with jnd_patch.save_estimator)")
        bad = int((~torch.isfinite(t)).sum())
        if bad:
            raise EstimatorFileError(f"{path!r}: tensor {name!r} holds {bad} non-finite value(s) (NaN/inf) of "
                                     f"{t.numel()}; the training run diverged or the file is damaged: retrain or use "
                                     "an earlier checkpoint")
