"""All transformers-version glue lives here, and nowhere else.

Supported: 4.40.1 (OpenVLA's pin; layer returns a tuple, RoPE inside each attention,
attention returns ``(out, weights, cache)`` and scales by ``1/sqrt(head_dim)``, cache passed
as ``past_key_value``) and 5.27.1 (layer returns a tensor, RoPE at model level and passed to
each attention as ``position_embeddings``, attention returns ``(out, weights)`` and scales by
its ``scaling`` attribute, cache passed as ``cache``). Versions in between or newer get a
warning; the switch points below are the releases that changed each behaviour.
"""

from __future__ import annotations

import warnings
from typing import Any

import torch
import transformers
from packaging.version import Version
from torch import nn
from transformers.cache_utils import DynamicCache
from transformers.models.llama.modeling_llama import apply_rotary_pos_emb, repeat_kv

from ..errors import UnsupportedModelError

TESTED_VERSIONS = ("4.40.1", "5.27.1")
MIN_VERSION = Version("4.40.0")
VERSION = Version(transformers.__version__)
LAYER_RETURNS_TUPLE = VERSION < Version("4.54.0")
ATTENTION_REFACTOR = Version("4.48.0")  # attention: ``scaling`` attribute, returns (out, weights)
ATTENTION_RETURNS_CACHE = VERSION < ATTENTION_REFACTOR
CACHE_KWARGS = ("cache", "past_key_values", "past_key_value")
CACHE_KWARG = "cache" if VERSION >= Version("5.24.0") else "past_key_values"
# the keyword a decoder layer passes its attention the cache under
ATTENTION_CACHE_KWARG = "cache" if VERSION >= Version("5.24.0") else (
    "past_key_values" if VERSION >= Version("4.56.0") else "past_key_value")
ADDITIVE_4D_MASKS = VERSION >= Version("4.41.0")  # transformers PR #30348
REMOTE_CODE_BREAKS = Version("4.50.0")  # OpenVLA's hub code (trust_remote_code) fails from here on

__all__ = [
    "apply_rotary_pos_emb",
    "repeat_kv",
    "check_version",
    "find_cache",
    "cache_length",
    "layer_output",
    "rotary_cos_sin",
    "output_cache",
    "causal_lm_output",
    "CACHE_KWARG",
    "ATTENTION_CACHE_KWARG",
    "attention_output",
    "attention_scaling",
    "full_attention_mask",
]


def check_version() -> None:
    """Refuse transformers older than 4.40; warn on versions other than the tested ones."""
    if VERSION < MIN_VERSION:
        raise UnsupportedModelError(
            f"transformers {VERSION} is not supported; install one of the tested versions "
            f"{', '.join(TESTED_VERSIONS)}"
        )
    if str(VERSION) not in TESTED_VERSIONS:
        warnings.warn(
            f"jnd-patch is tested with transformers {' and '.join(TESTED_VERSIONS)}; "
            f"{VERSION} may work but is untested",
            stacklevel=3,
        )


def remote_code_works() -> bool:
    """Whether OpenVLA's hub code (``trust_remote_code``) runs on this transformers.

    From 4.50 on it breaks: its ``_supports_sdpa`` property fails, and an empty-but-truthy
    ``DynamicCache`` makes ``generate`` drop the image (constant actions).
    """
    return VERSION < REMOTE_CODE_BREAKS


def find_cache(kwargs: dict[str, Any]) -> Any:
    """The KV cache object passed to a decoder or layer call, whatever its keyword."""
    for name in CACHE_KWARGS:
        if kwargs.get(name) is not None:
            return kwargs[name]
    return None


def fixed_size_cache(cache: Any) -> str | None:
    """The class name of a cache the patch cannot write a compressed prefill into, else None.

    Pruning leaves each later layer a shorter K/V, and reuse writes the visual block by index; both
    append through ``Cache.update`` without ``cache_position``, which a ``DynamicCache`` (the default
    of every forward and of ``generate``) or a legacy tuple takes, and a preallocated ``StaticCache``
    (``generate(cache_implementation="static")``) or any other cache class does not.
    """
    if cache is None or isinstance(cache, (tuple, list, DynamicCache)):
        return None
    return type(cache).__name__


def cache_length(cache: Any, layer: int = 0) -> int:
    """Tokens already in ``cache`` at ``layer`` (legacy tuples, Cache objects or None)."""
    if cache is None:
        return 0
    if isinstance(cache, (tuple, list)):
        return int(cache[layer][0].shape[-2]) if len(cache) > layer else 0
    return int(cache.get_seq_length(layer))


def layer_output(hidden: torch.Tensor, kwargs: dict[str, Any]) -> Any:
    """What a decoder layer returns in this transformers version."""
    if not LAYER_RETURNS_TUPLE:
        return hidden
    out: tuple = (hidden,)
    if kwargs.get("output_attentions"):
        out += (None,)
    if kwargs.get("use_cache"):
        out += (find_cache(kwargs),)
    return out


def attention_scaling(attn: nn.Module) -> float | None:
    """The factor this version's attention multiplies ``q @ k^T`` by; None for ``1/sqrt(head_dim)``.

    From 4.48 on the module's ``scaling`` attribute (a subclass or a user may change it);
    before, the attention has none and always uses ``1/sqrt(head_dim)``. None (SDPA's own
    default) keeps the default case bit-identical to a call without ``scale``.
    """
    if ATTENTION_RETURNS_CACHE:
        return None
    scaling = getattr(attn, "scaling", None)
    return None if scaling is None or float(scaling) == attn.head_dim ** -0.5 else float(scaling)


def attention_output(out: torch.Tensor, cache: Any) -> tuple:
    """What this version's attention module returns: ``(out, weights[, cache])``.

    The patch computes no weights (``None``, as SDPA gives), but keeps the structure, so a
    hook on ``self_attn`` reading ``output[0]`` / ``output[1]`` works as without the patch.
    """
    return (out, None, cache) if ATTENTION_RETURNS_CACHE else (out, None)


def rotary_cos_sin(decoder: nn.Module, like: torch.Tensor, position_ids: torch.Tensor):
    """RoPE (cos, sin) of shape (1, L, head_dim) for ``position_ids`` (1, L)."""
    rotary = getattr(decoder, "rotary_emb", None)
    if rotary is None:  # 4.40-4.47: one rotary module per attention
        rotary = decoder.layers[0].self_attn.rotary_emb
    return rotary(like, position_ids)


def output_cache(output: Any) -> Any:
    """The cache returned by a causal-LM forward."""
    return getattr(output, "cache", None) if CACHE_KWARG == "cache" else output.past_key_values


def causal_lm_output(logits: torch.Tensor, cache: Any) -> Any:
    """A causal-LM forward's output from its logits and cache (the cache field is ``cache`` from 5.24 on)."""
    from transformers.modeling_outputs import CausalLMOutputWithPast

    return CausalLMOutputWithPast(logits=logits, **{"cache" if CACHE_KWARG == "cache" else "past_key_values": cache})


def full_attention_mask(embeds: torch.Tensor) -> torch.Tensor:
    """A 4D mask that lets every position attend to every other one (bidirectional attention).

    Stock transformers builds a causal mask unless given a 4D one; 4.40 reads a 4D mask as
    1 = attend, 4.41 and later take it additive (0 = attend) and pass it on as is.
    """
    b, n = embeds.shape[:2]
    fill = torch.zeros if ADDITIVE_4D_MASKS else torch.ones
    return fill(b, 1, n, n, dtype=embeds.dtype, device=embeds.device)
