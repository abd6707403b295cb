"""Small trainable VLA policies in the two families the plugin supports, saved as hub-style directories.

``BCOpenVLA``: OpenVLA's structure (``vision_backbone`` -> ``projector`` -> ``LlamaForCausalLM`` at
``language_model``, ``[BOS][256 visual][prompt]``, 7 greedy action tokens over 256 bins, ids
31744..31999 as OpenVLA's tokenizer has them). ``BCOFT``: OpenVLA-OFT's (two views, a proprio
token, 56 zero-embedded action slots in one bidirectional pass, an L1-regression head giving
chunks of 8). Both reuse the decode and read-out code of the stand-ins in :mod:`jnd_patch.families.architectures`
(so ``jnd_patch.apply`` recognises them with no ``layout=`` argument) and replace the one-conv patch
embedding with a small conv stem with a learned 2D position embedding, which a policy needs to
localise objects to a few millimetres. Their ``predict_action`` takes the proprio state normalised
by ``normalised_proprio`` and returns un-normalised actions (OpenVLA's q01/q99 bounds, gripper left in the data's 0 =
close .. 1 = open), as the real models do with their dataset statistics.

Checkpoints are directories written by ``save_pretrained`` (``model.safetensors`` +
``config.json``, via ``huggingface_hub.PyTorchModelHubMixin``; no pickle) and read by
``load_bc_policy``, which checks the config against itself and the weights file's header before
``from_pretrained`` builds anything; the config carries the architecture, the normalisation
statistics and the provenance (data, steps, seed, held-out metrics, command).
"""

from __future__ import annotations

import contextlib
import inspect
import json
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch
from huggingface_hub import PyTorchModelHubMixin
from safetensors import SafetensorError, safe_open
from torch import nn

from ..errors import CheckpointError, JNDPatchError, check_int
from .architectures import SmallOFT, SmallOpenVLA, small_llama_config
from .normalise import Normaliser
from .openvla import ACTION_DIM, ACTION_TOKEN_END, N_BINS, PROPRIO_DIM

POLICY_TAG = "jnd_patch.policy"  # config.json key that marks a checkpoint of this module


class ConvPatchEmbed(nn.Module):
    """Image (C, 224, 224) -> (16 x 16, dim): a 7 px patchify conv, a 3x3 conv, a 2x2 merge."""

    def __init__(self, in_ch: int, channels: int, dim: int, image: int = 224, grid: int = 16) -> None:
        super().__init__()
        first = image // (2 * grid)
        if first * 2 * grid != image:
            raise ValueError(f"image {image} is not 2 * {grid} * an integer patch")
        self.net = nn.Sequential(
            nn.Conv2d(in_ch, channels, first, stride=first), nn.GELU(),
            nn.Conv2d(channels, channels, 3, padding=1), nn.GELU(),
            nn.Conv2d(channels, dim, 2, stride=2),
        )
        self.num_patches = grid * grid
        self.position = nn.Parameter(torch.zeros(1, self.num_patches, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x).flatten(2).transpose(1, 2) + self.position


class ConvFeaturizer(nn.Module):
    def __init__(self, in_ch: int, channels: int, dim: int) -> None:
        super().__init__()
        self.patch_embed = ConvPatchEmbed(in_ch, channels, dim)
        self.norm = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(self.patch_embed(x))


class ConvVisionBackbone(nn.Module):
    """Each view's 6 channels (OpenVLA's two normalisations of one RGB frame) -> its own 256 tokens."""

    def __init__(self, channels: int, dim: int, num_images: int) -> None:
        super().__init__()
        self.num_images_in_input = num_images
        self.featurizer = ConvFeaturizer(6, channels, dim)
        self.embed_dim = dim

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        views = pixel_values.split(6, dim=1)
        return torch.cat([self.featurizer(v) for v in views], dim=1)


def _llama(hidden: int, layers: int, heads: int, kv_heads: int, intermediate: int):
    cfg = small_llama_config(layers=layers, hidden=hidden, heads=heads, kv_heads=kv_heads, intermediate=intermediate)
    cfg.tie_word_embeddings = True  # halves the file: the 32064-row embedding is most of the weights
    return cfg


def action_tokens(normalised: np.ndarray) -> np.ndarray:
    """Normalised actions in [-1, 1] -> OpenVLA's action token ids (31744..31999)."""
    bins = np.linspace(-1.0, 1.0, N_BINS)
    return ACTION_TOKEN_END - np.digitize(np.clip(normalised, -1.0, 1.0), bins)


class _PolicyMixin:
    """What both families share: statistics, provenance, the conv stem."""

    def _setup(self, channels: int, vision_dim: int, views: int, action_stats: dict, proprio_stats: dict | None,
               provenance: dict | None) -> None:
        self.vision_backbone = ConvVisionBackbone(channels, vision_dim, views)
        self.action_norm = Normaliser(action_stats)
        self.proprio_norm = Normaliser(proprio_stats) if proprio_stats else None
        self.provenance = dict(provenance or {})


CARD = """---
{{ card_data }}
---

A small VLA policy trained by behaviour cloning with jnd-patch
(`python -m jnd_patch.training.policy_train`) on scripted-expert LIBERO demonstrations. Load it with
`jnd_patch.load_policy(DIR)`; its `config.json` carries the normalisation statistics and the
provenance (data, train / held-out demonstrations, steps, seed, held-out metrics, command). How
such a policy is made: `docs/training.md` in the jnd-patch repository ("The policies trained here").
"""


class BCOpenVLA(SmallOpenVLA, _PolicyMixin, PyTorchModelHubMixin, library_name="jnd-patch", model_card_template=CARD,
                tags=["jnd-patch", "openvla-family"]):
    """OpenVLA-family policy trained by behaviour cloning (see module docstring)."""

    def __init__(self, hidden: int = 64, layers: int = 4, heads: int = 2, kv_heads: int = 1, intermediate: int = 256,
                 channels: int = 32, vision_dim: int = 128, action_stats: dict | None = None,
                 provenance: dict | None = None, **_: Any) -> None:
        super().__init__(config=_llama(hidden, layers, heads, kv_heads, intermediate), vision_dim=vision_dim)
        stats = action_stats or default_action_stats()
        self._setup(channels, vision_dim, 1, stats, None, provenance)
        self.language_model.tie_weights()
        self.eval()

    def predict_action(self, input_ids: torch.Tensor, pixel_values: torch.Tensor, unnorm_key: str | None = None,
                       **kwargs) -> np.ndarray:
        """(7,) un-normalised action (gripper 0 = close .. 1 = open), decoded greedily as OpenVLA does."""
        return self.action_norm.unnormalise(super().predict_action(input_ids, pixel_values))

    def teacher_forced_logits(self, input_ids: torch.Tensor, pixel_values: torch.Tensor,
                              tokens: torch.Tensor) -> torch.Tensor:
        """Logits (B, 7, vocab) that predict the 7 action ``tokens`` (B, 7) after the prompt (training)."""
        ids = torch.cat([input_ids, tokens], dim=1)
        embeds = self.embed(ids, pixel_values)
        hidden = self.language_model.model(inputs_embeds=embeds, use_cache=False).last_hidden_state
        return self.language_model.lm_head(hidden[:, -ACTION_DIM - 1 : -1])  # only the 7 read-out rows


class BCOFT(SmallOFT, _PolicyMixin, PyTorchModelHubMixin, library_name="jnd-patch", model_card_template=CARD,
            tags=["jnd-patch", "openvla-oft-family"]):
    """OpenVLA-OFT-family policy trained by behaviour cloning (L1 on chunks of 8; see module docstring)."""

    def __init__(self, hidden: int = 64, layers: int = 4, heads: int = 2, kv_heads: int = 1, intermediate: int = 256,
                 channels: int = 32, vision_dim: int = 128, action_stats: dict | None = None,
                 proprio_stats: dict | None = None, provenance: dict | None = None, **_: Any) -> None:
        super().__init__(config=_llama(hidden, layers, heads, kv_heads, intermediate), vision_dim=vision_dim)
        self._setup(channels, vision_dim, 2, action_stats or default_action_stats(),
                    proprio_stats or default_proprio_stats(), provenance)
        self.language_model.tie_weights()
        self.eval()

    def normalised_proprio(self, proprio: np.ndarray | torch.Tensor) -> torch.Tensor:
        raw = proprio.detach().cpu().numpy() if isinstance(proprio, torch.Tensor) else np.asarray(proprio)
        dtype = self.projector.fc1.weight.dtype
        return torch.as_tensor(self.proprio_norm.normalise(raw), dtype=dtype, device=self.projector.fc1.weight.device)

    @torch.no_grad()
    def predict_action(self, input_ids: torch.Tensor, pixel_values: torch.Tensor, proprio: torch.Tensor,
                       unnorm_key: str | None = None, **kwargs) -> np.ndarray:
        """(8, 7) un-normalised actions; ``proprio`` normalised (``normalised_proprio``), as SmallOFT takes it."""
        return self.action_norm.unnormalise(super().predict_action(input_ids, pixel_values, proprio))


def default_action_stats() -> dict:
    """Identity bounds: arm dims already in [-1, 1] (the expert's clipped OSC deltas), gripper raw."""
    return {"q01": [-1.0] * 6 + [0.0], "q99": [1.0] * 6 + [1.0], "mask": [True] * 6 + [False]}


def default_proprio_stats() -> dict:
    return {"q01": [-1.0] * 8, "q99": [1.0] * 8, "mask": [True] * 8}


FAMILIES: dict[str, type[nn.Module]] = {"openvla": BCOpenVLA, "oft": BCOFT}
CONFIG, WEIGHTS = "config.json", "model.safetensors"
# Architecture fields and their upper bounds: far above any policy here (OpenVLA-7B: hidden 4096, 32 layers), low
# enough that a typo is refused before anything is allocated.
ARCHITECTURE = {"hidden": 16384, "layers": 128, "heads": 256, "kv_heads": 256, "intermediate": 65536,
                "channels": 4096, "vision_dim": 16384}
_SAVED_AT = {  # field -> (tensor, axis) of the weights file that holds its value
    "hidden": ("language_model.model.norm.weight", 0),
    "intermediate": ("language_model.model.layers.0.mlp.gate_proj.weight", 0),
    "channels": ("vision_backbone.featurizer.patch_embed.net.0.weight", 0),
    "vision_dim": ("vision_backbone.featurizer.patch_embed.net.4.weight", 0),
}
_K_PROJ = "language_model.model.layers.0.self_attn.k_proj.weight"
OFT_ONLY = ("action_head.", "proprio_projector.")  # tensors only the OFT family has
_RETRAIN = ("restore the file from the training run's output directory (or retrain: python -m "
            "jnd_patch.training.policy_train)")


def load_bc_policy(path: str | Path, device: str | torch.device = "cpu") -> nn.Module:
    """A trained policy directory (``config.json`` with ``jnd_patch.policy``: its family).

    The config (field types and ranges, statistics, provenance) and the weights file's header are
    checked before the model is built, so a config that cannot be these weights allocates nothing;
    the weights then load strictly (no tensor is left at its random initialisation). Every refusal
    is a CheckpointError naming the file, the field or tensor, and the fix.
    """
    root = Path(path)
    family, fields = _checked_config(root)
    _check_weights(root, family, fields, _weight_shapes(root))
    try:  # huggingface_hub prints "Loading weights from local directory": stdout is for results
        with contextlib.redirect_stdout(sys.stderr):
            model = FAMILIES[family].from_pretrained(root, strict=True)
    except RuntimeError as exc:  # a tensor the header checks do not cover
        why = " ".join(str(exc).split())  # torch's message spans lines
        raise CheckpointError(f"{root / WEIGHTS} does not fit {root / CONFIG}: {why}; {_RETRAIN}") from exc
    return model.to(device).eval()


def _checked_config(root: Path) -> tuple[str, dict[str, int]]:
    """(family, architecture fields) of ``root/config.json``, every field checked."""
    file = root / CONFIG
    try:
        cfg = json.loads(file.read_text())
    except FileNotFoundError as exc:
        raise CheckpointError(f"{root} has no {CONFIG}: not a policy directory written by "
                              "jnd_patch.training.policy_train") from exc
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"{file} is not readable JSON ({exc}); {_RETRAIN}") from exc
    if not isinstance(cfg, dict):
        raise CheckpointError(f"{file} must hold a JSON object, got {type(cfg).__name__}; {_RETRAIN}")
    family = cfg.get(POLICY_TAG)
    if family not in FAMILIES:
        raise CheckpointError(f"{file} names family {family!r}; expected one of {sorted(FAMILIES)}")
    defaults = inspect.signature(FAMILIES[family].__init__).parameters
    hint = f"; set it to the value the weights were trained with ({_RETRAIN})"
    fields = {name: check_int(f"{file} field {name!r}", cfg.get(name, defaults[name].default), 1, high, hint=hint,
                              error=CheckpointError) for name, high in ARCHITECTURE.items()}
    if fields["hidden"] % fields["heads"] or fields["heads"] % fields["kv_heads"]:
        raise CheckpointError(f"{file} fields 'hidden' ({fields['hidden']}), 'heads' ({fields['heads']}) and "
                              f"'kv_heads' ({fields['kv_heads']}): heads must divide hidden and kv_heads heads{hint}")
    for stat, dim in (("action_stats", ACTION_DIM), ("proprio_stats", PROPRIO_DIM))[: 2 if family == "oft" else 1]:
        if stat not in cfg:
            raise CheckpointError(f"{file} has no field {stat!r}: the policy would un-normalise with identity bounds; "
                                  f"{_RETRAIN}")
        try:
            size = Normaliser(cfg[stat], name=f"{file} field {stat!r}").q01.shape
        except JNDPatchError as exc:
            raise CheckpointError(str(exc)) from exc
        if size != (dim,):
            raise CheckpointError(f"{file} field {stat!r} has {size[0]} values per bound, the {family} family "
                                  f"needs {dim}; {_RETRAIN}")
    prov = cfg.get("provenance") or {}
    if not isinstance(prov, dict):
        raise CheckpointError(f"{file} field 'provenance' must be a JSON object, got {type(prov).__name__}")
    config = prov["config"] if isinstance(prov.get("config"), dict) else {}
    named = {f"provenance.{where}{key}": value for where, source in (("", prov), ("config.", config))
             for key in ("family", "layout") if (value := source.get(key)) is not None}  # "layout": before the rename
    for where, value in named.items():
        if value is not None and value != family:
            raise CheckpointError(f"{file}: {where} is {value!r} but {POLICY_TAG} is {family!r}; one of them was "
                                  f"edited: set {POLICY_TAG} to the family the policy was trained as")
    return family, fields


def _weight_shapes(root: Path) -> dict[str, tuple[int, ...]]:
    """Tensor name -> shape from the weights file's header (nothing is loaded); pickle is refused."""
    file = root / WEIGHTS
    if not file.is_file():
        pickled = sorted(p.name for p in root.iterdir() if p.suffix in (".bin", ".pt", ".pth", ".ckpt"))
        if pickled:
            raise CheckpointError(f"{root} has {pickled} but no {WEIGHTS}: jnd-patch loads no pickle (it can run "
                                  "code); convert a file you trust with safetensors.torch.save_file(torch.load(F, "
                                  f"weights_only=True), '{file}')")
        raise CheckpointError(f"{root} has no {WEIGHTS}; {_RETRAIN}")
    try:
        with safe_open(file, framework="pt") as f:
            return {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    except SafetensorError as exc:
        with open(file, "rb") as fh:
            head = fh.read(9)
        if _pickled(head):
            raise CheckpointError(f"{file} is a pickle (torch.save), not safetensors: jnd-patch loads no pickle; "
                                  "convert a file you trust with safetensors.torch.save_file(torch.load(F, "
                                  f"weights_only=True), '{file}')") from exc
        raise CheckpointError(f"{file} is truncated or no safetensors file ({exc}); {_RETRAIN}") from exc


def _pickled(head: bytes) -> bool:
    """Whether a file's first bytes are torch.save's: a zip archive, or a legacy pickle (PROTO opcode
    0x80 and a protocol 2-5). A safetensors file opens with its header's 8-byte little-endian length,
    whose low byte may be 0x80 too, then ``{``: that one is truncated or damaged, not a pickle."""
    if head[:4] == b"PK\x03\x04":
        return True
    return head[:1] == b"\x80" and len(head) > 1 and 2 <= head[1] <= 5 and head[8:9] != b"{"


def _check_weights(root: Path, family: str, fields: dict[str, int], shapes: dict[str, tuple[int, ...]]) -> None:
    """The config's fields and family against the shapes and names the weights were saved with."""
    file, cfg = root / WEIGHTS, root / CONFIG
    saved = {name: shapes[key][axis] for name, (key, axis) in _SAVED_AT.items() if len(shapes.get(key, ())) > axis}
    layers = {int(m.group(1)) for k in shapes if (m := re.match(r"language_model\.model\.layers\.(\d+)\.", k))}
    if layers:
        saved["layers"] = max(layers) + 1
    for name, value in saved.items():
        if fields[name] != value:
            raise CheckpointError(f"{cfg} field {name!r} is {fields[name]} but {file} was saved with {value}; set it "
                                  f"back to {value}, or pair each config with its own weights")
    rows = shapes.get(_K_PROJ, (None,))[0]
    if rows is not None and rows * fields["heads"] != fields["kv_heads"] * fields["hidden"]:
        raise CheckpointError(f"{cfg} fields 'heads' ({fields['heads']}) and 'kv_heads' ({fields['kv_heads']}) do "
                              f"not fit {file}: its {_K_PROJ} has {rows} rows, not hidden / heads * kv_heads; set "
                              "them back to the values the weights were trained with")
    held = "oft" if any(k.startswith(OFT_ONLY) for k in shapes) else "openvla"
    if held != family:
        raise CheckpointError(f"{cfg} names family {family!r} but {file} holds weights of the {held!r} family "
                              f"({'with' if held == 'oft' else 'without'} {' / '.join(OFT_ONLY)} tensors): the config "
                              "and the weights come from different checkpoints; put each checkpoint's files together")


__all__ = ["ARCHITECTURE", "BCOFT", "CONFIG", "FAMILIES", "OFT_ONLY", "POLICY_TAG", "WEIGHTS", "BCOpenVLA",
           "ConvVisionBackbone", "Normaliser", "action_tokens", "default_action_stats", "default_proprio_stats",
           "load_bc_policy"]
