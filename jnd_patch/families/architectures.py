"""Small model architectures with OpenVLA's and OpenVLA-OFT's module structure and layouts.

They are the base classes of the behaviour-cloned policies (``families.policies``), of the
random-weight stand-ins the tests and the ``tiny`` / ``tiny-oft`` policy names use, and of the
7B-shaped speed models of the benchmarks. OpenVLA's facts (token ids, image normalisation,
OFT's chunk constants) are in :mod:`jnd_patch.families.openvla`; test inputs in
:mod:`jnd_patch.testing`.

``SmallOpenVLA`` mirrors OpenVLA as loaded from the hub: ``vision_backbone`` (patch
embedding to a 16x16 grid per image), ``projector`` and a ``LlamaForCausalLM`` at
``language_model``; the prefill is ``[BOS][256 visual][prompt]`` and ``predict_action``
decodes 7 action tokens greedily (one prefill + 6 one-token forwards on the KV cache),
exactly the call pattern of ``generate``. ``SmallOFT`` mirrors OpenVLA-OFT: two views, a
proprio token, 56 action slots decoded in one bidirectional forward, an L1-regression
head giving chunks of 8 actions. Randomly initialised, their actions mean nothing.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from transformers import LlamaConfig, LlamaForCausalLM

from ..hooks import compat
from .openvla import (
    ACTION_DIM,
    ACTION_SLOTS,
    ACTION_TOKEN_END,
    N_BINS,
    NUM_ACTIONS_CHUNK,
    PROPRIO_DIM,
    STOP_INDEX,
    VOCAB,
    with_empty_token,
)


@contextmanager
def _seeded(seed: int) -> Iterator[None]:
    """Seed the CPU RNG for weight initialisation only: the caller's global RNG state is restored after."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        yield


def small_llama_config(layers: int = 12, hidden: int = 64, heads: int = 4, kv_heads: int = 2,
                      intermediate: int = 128, attn: str = "sdpa") -> LlamaConfig:
    cfg = LlamaConfig(vocab_size=VOCAB, hidden_size=hidden, intermediate_size=intermediate,
                      num_hidden_layers=layers, num_attention_heads=heads, num_key_value_heads=kv_heads,
                      max_position_embeddings=2048, rms_norm_eps=1e-6, bos_token_id=1, eos_token_id=2)
    cfg._attn_implementation = attn
    return cfg


class _PatchEmbed(nn.Module):
    def __init__(self, in_ch: int, dim: int, patch: int, image: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(in_ch, dim, patch, stride=patch)
        self.num_patches = (image // patch) ** 2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class _Featurizer(nn.Module):
    def __init__(self, in_ch: int, dim: int, patch: int, image: int) -> None:
        super().__init__()
        self.patch_embed = _PatchEmbed(in_ch, dim, patch, image)
        self.norm = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(self.patch_embed(x))


class SmallVisionBackbone(nn.Module):
    """One featurizer over each image's 6 channels (OpenVLA: DINOv2 + SigLIP, fused)."""

    def __init__(self, dim: int = 96, patch: int = 14, image: int = 224, num_images: int = 1) -> None:
        super().__init__()
        self.num_images_in_input = num_images
        self.featurizer = _Featurizer(6, dim, patch, image)
        self.embed_dim = dim

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        views = pixel_values.split(6, dim=1)
        return torch.cat([self.featurizer(v) for v in views], dim=1)


class SmallProjector(nn.Module):
    def __init__(self, vision_dim: int, llm_dim: int) -> None:
        super().__init__()
        self.fc1, self.act, self.fc2 = nn.Linear(vision_dim, 2 * llm_dim), nn.GELU(), nn.Linear(2 * llm_dim, llm_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class SmallOpenVLA(nn.Module):
    """OpenVLA-shaped VLA with random weights (see module docstring)."""

    def __init__(self, config: LlamaConfig | None = None, vision_dim: int = 96, seed: int = 0) -> None:
        super().__init__()
        config = config or small_llama_config()
        self.config = config
        with _seeded(seed):
            self.vision_backbone = SmallVisionBackbone(vision_dim)
            self.projector = SmallProjector(vision_dim, config.hidden_size)
            self.language_model = LlamaForCausalLM(config)
        self.bin_centers = np.linspace(-1, 1, N_BINS)
        self.bin_centers = (self.bin_centers[:-1] + self.bin_centers[1:]) / 2.0
        self.eval()

    def embed(self, input_ids: torch.Tensor, pixel_values: torch.Tensor) -> torch.Tensor:
        """``[BOS][projected patches][rest of input_ids]`` as the decoder sees it."""
        patches = self.projector(self.vision_backbone(pixel_values.to(self.projector.fc1.weight.dtype)))
        text = self.language_model.get_input_embeddings()(input_ids)
        return torch.cat([text[:, :1], patches, text[:, 1:]], dim=1)

    def forward(self, input_ids: torch.Tensor, attention_mask: torch.Tensor | None = None,
                pixel_values: torch.Tensor | None = None, past_key_values=None, use_cache: bool = True,
                logits_to_keep: int = 0):
        """``logits_to_keep=k``: the logits of the last ``k`` positions only (0: all). The action reads
        at most 7, and on a 64-wide model the LM head over 32,064 rows costs more than the decoder."""
        lm = self.language_model
        if past_key_values is not None:  # cached decode step, as in Prismatic
            inputs = {"input_ids": input_ids, compat.CACHE_KWARG: past_key_values}
        else:
            embeds = self.embed(input_ids, pixel_values)
            mask = None
            if attention_mask is not None:
                mask = torch.ones(embeds.shape[:2], dtype=attention_mask.dtype, device=embeds.device)
            inputs = {"inputs_embeds": embeds, "attention_mask": mask}
        if not logits_to_keep:
            return lm(**inputs, use_cache=use_cache)
        out = lm.model(**inputs, use_cache=use_cache)
        return compat.causal_lm_output(lm.lm_head(out.last_hidden_state[:, -logits_to_keep:]), compat.output_cache(out))

    @torch.no_grad()
    def predict_action_tokens(self, input_ids: torch.Tensor, pixel_values: torch.Tensor,
                              attention_mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Greedy decode of the 7 action tokens; returns (tokens (7,), logits (7, vocab))."""
        input_ids = with_empty_token(input_ids)
        out = self(input_ids, attention_mask=torch.ones_like(input_ids), pixel_values=pixel_values, logits_to_keep=1)
        tokens, logits = [], []
        for i in range(ACTION_DIM):
            step_logits = out.logits[:, -1]
            nxt = step_logits.argmax(-1, keepdim=True)
            tokens.append(nxt)
            logits.append(step_logits)
            if i + 1 < ACTION_DIM:
                out = self(nxt, pixel_values=pixel_values, past_key_values=compat.output_cache(out))
        return torch.cat(tokens, dim=1)[0], torch.cat(logits, dim=0)

    def predict_action(self, input_ids: torch.Tensor, pixel_values: torch.Tensor,
                       unnorm_key: str | None = None, **kwargs) -> np.ndarray:
        """Normalised actions in [-1, 1] (no dataset statistics for a random model)."""
        tokens, _ = self.predict_action_tokens(input_ids, pixel_values)
        bins = np.clip(ACTION_TOKEN_END - tokens.cpu().numpy() - 1, 0, N_BINS - 2)
        return self.bin_centers[bins]


# ---- OpenVLA-OFT ------------------------------------------------------------------------


class SmallProprioProjector(nn.Module):
    """OFT's ``ProprioProjector``: Linear proprio_dim -> D, GELU, Linear D -> D (same parameter names)."""

    def __init__(self, llm_dim: int, proprio_dim: int = PROPRIO_DIM) -> None:
        super().__init__()
        self.fc1, self.act_fn1, self.fc2 = nn.Linear(proprio_dim, llm_dim), nn.GELU(), nn.Linear(llm_dim, llm_dim)

    def forward(self, proprio: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act_fn1(self.fc1(proprio)))


class _MLPResNetBlock(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.ffn = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, dim), nn.ReLU())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.ffn(x)


class _MLPResNet(nn.Module):
    def __init__(self, num_blocks: int, input_dim: int, hidden_dim: int, output_dim: int) -> None:
        super().__init__()
        self.layer_norm1, self.fc1, self.relu = nn.LayerNorm(input_dim), nn.Linear(input_dim, hidden_dim), nn.ReLU()
        self.mlp_resnet_blocks = nn.ModuleList([_MLPResNetBlock(hidden_dim) for _ in range(num_blocks)])
        self.layer_norm2, self.fc2 = nn.LayerNorm(hidden_dim), nn.Linear(hidden_dim, output_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.relu(self.fc1(self.layer_norm1(x)))
        for block in self.mlp_resnet_blocks:
            x = block(x)
        return self.fc2(self.layer_norm2(x))


class SmallL1RegressionActionHead(nn.Module):
    """OFT's ``L1RegressionActionHead``: the 7 slot states of each chunk step, concatenated, -> MLP-ResNet -> 7."""

    def __init__(self, input_dim: int, hidden_dim: int, action_dim: int = ACTION_DIM) -> None:
        super().__init__()
        self.action_dim = action_dim
        self.model = _MLPResNet(2, input_dim * action_dim, hidden_dim, action_dim)

    def predict_action(self, actions_hidden_states: torch.Tensor) -> torch.Tensor:
        """(B, chunk * 7, D) -> (B, chunk, 7)."""
        return self.model(actions_hidden_states.reshape(actions_hidden_states.shape[0], NUM_ACTIONS_CHUNK, -1))


@dataclass
class SmallOFTOutput:
    actions: torch.Tensor  # (1, 8, 7)
    last_hidden_state: torch.Tensor  # (1, L, D), after the final norm


class SmallOFT(nn.Module):
    """OpenVLA-OFT-shaped VLA with random weights: its actions mean nothing.

    Mirrors OFT's ``predict_action`` (moojink/openvla-oft, L1-regression head, proprio on):
    two views (primary, wrist; ``pixel_values`` (1, 12, 224, 224)) give 512 projected
    patches, the proprio token follows them, then the prompt (``29871`` appended), 56
    zero-embedded action slots and ``</s>``. ONE bidirectional forward of the Llama decoder
    (an explicit all-visible 4D mask, stock transformers); the action head reads the final
    hidden states at OFT's offsets ``NUM_PATCHES + NUM_PROMPT_TOKENS`` (513 + prompt tokens
    after BOS) onward, i.e. from the last prompt token: OFT's read-out is shifted by one like
    next-token prediction, ``[L-58, L-2)`` of an ``L``-token sequence. Unlike the real model,
    the head and the proprio projector are submodules, and ``predict_action`` goes through
    ``forward`` (the real one calls ``language_model`` directly). Returns normalised actions
    (no dataset statistics for a random model).
    """

    def __init__(self, config: LlamaConfig | None = None, vision_dim: int = 96, seed: int = 0) -> None:
        super().__init__()
        config = config or small_llama_config()
        self.config = config
        with _seeded(seed):
            self.vision_backbone = SmallVisionBackbone(vision_dim, num_images=2)
            self.projector = SmallProjector(vision_dim, config.hidden_size)
            self.language_model = LlamaForCausalLM(config)
            self.proprio_projector = SmallProprioProjector(config.hidden_size)
            self.action_head = SmallL1RegressionActionHead(config.hidden_size, config.hidden_size)
        self.eval()

    @property
    def num_patches(self) -> int:
        """Positions between BOS and the prompt: visual patches of all views + the proprio token."""
        backbone = self.vision_backbone
        return backbone.featurizer.patch_embed.num_patches * backbone.num_images_in_input + 1

    def _prepare_input_for_action_prediction(self, input_ids: torch.Tensor) -> torch.Tensor:
        """``[prompt][56 placeholder ids][</s>]``, as the OFT method of the same name (OFT is recognised by it)."""
        slots = torch.full_like(input_ids[:, :1], 1).expand(-1, ACTION_SLOTS)
        return torch.cat([input_ids, slots, torch.full_like(input_ids[:, :1], STOP_INDEX)], dim=1)

    def embed(self, input_ids: torch.Tensor, pixel_values: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """``[BOS][projected patches][proprio][prompt][zeroed slots][</s>]`` as the decoder sees it."""
        dtype = self.projector.fc1.weight.dtype
        ids = self._prepare_input_for_action_prediction(input_ids)
        text = self.language_model.get_input_embeddings()(ids)
        slot = torch.zeros(ids.shape[1], 1, dtype=text.dtype, device=text.device)
        slot[-ACTION_SLOTS - 1 : -1] = 1
        text = text * (1 - slot)  # OFT zeroes the action-slot embeddings
        patches = self.projector(self.vision_backbone(pixel_values.to(dtype)))
        prop = torch.as_tensor(proprio, dtype=dtype, device=patches.device).reshape(patches.shape[0], -1)
        prop = self.proprio_projector(prop)[:, None]
        return torch.cat([text[:, :1], patches, prop, text[:, 1:]], dim=1)

    def forward(self, input_ids: torch.Tensor, pixel_values: torch.Tensor, proprio: torch.Tensor,
                attention_mask: torch.Tensor | None = None) -> SmallOFTOutput:
        """One parallel-decoding forward; ``attention_mask`` (all ones, unpadded) is accepted and unused."""
        input_ids = with_empty_token(input_ids)
        embeds = self.embed(input_ids, pixel_values, proprio)
        out = self.language_model.model(inputs_embeds=embeds, attention_mask=compat.full_attention_mask(embeds),
                                        use_cache=False)
        hidden = out.last_hidden_state
        lo = self.num_patches + input_ids.shape[1] - 1  # NUM_PATCHES + NUM_PROMPT_TOKENS
        actions = self.action_head.predict_action(hidden[:, lo : lo + ACTION_SLOTS])
        return SmallOFTOutput(actions=actions, last_hidden_state=hidden)

    def action_chunk(self, input_ids: torch.Tensor, pixel_values: torch.Tensor,
                     proprio: torch.Tensor) -> torch.Tensor:
        """Differentiable (1, 8, 7) normalised action chunk."""
        return self(input_ids, pixel_values, proprio).actions

    @torch.no_grad()
    def predict_action(self, input_ids: torch.Tensor, pixel_values: torch.Tensor, proprio: torch.Tensor,
                       unnorm_key: str | None = None, **kwargs) -> np.ndarray:
        """(8, 7) normalised actions (float64, as OFT's un-normalised output); ``unnorm_key`` is ignored."""
        return self.action_chunk(input_ids, pixel_values, proprio)[0].double().cpu().numpy()
