"""OpenVLA's and OpenVLA-OFT's protocol facts, in one place (core: imports only torch / numpy).

The real checkpoints, the tiny stand-ins (``jnd_patch.tiny``), the adapters, the training
objective, the BC policies and the rollouts all read these; none of them restates a number.

* Tokens: the padded Llama-2 vocabulary has 32064 ids; an action dimension is one of 256
  bins, token id ``32000 - digitize(a, linspace(-1, 1, 256))``, i.e. ids 31744..31999.
  ``predict_action`` appends the empty token 29871 after ``"Out:"``, as at training time.
* Images: a 224x224 view becomes 6 channels, ImageNet-normalised (DINOv2) then
  0.5-normalised (SigLIP), and one 16x16 grid of projected patches.
* OFT's LIBERO set-up (``prismatic.vla.constants``): chunks of 8 actions of 7 dimensions
  decoded in 56 parallel slots followed by ``</s>`` (id 2); an 8-dim proprio state (eef
  position 3, axis-angle 3, gripper qpos 2).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import torch

ACTION_DIM = 7
VOCAB = 32064  # OpenVLA's padded Llama-2 vocabulary
N_BINS = 256
ACTION_TOKEN_END = 32000  # token id = 32000 - digitize(a), so the bins are ids 31744..31999
ACTION_TOKEN_START = ACTION_TOKEN_END - N_BINS
EMPTY_TOKEN = 29871  # appended after "Out:" by predict_action, as at training time

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

NUM_ACTIONS_CHUNK = 8  # OFT's LIBERO constants (prismatic.vla.constants)
PROPRIO_DIM = 8  # eef position (3) + axis-angle (3) + gripper qpos (2)
ACTION_SLOTS = NUM_ACTIONS_CHUNK * ACTION_DIM
STOP_INDEX = 2  # </s>, appended after the action slots (seen at training time)


def with_empty_token(input_ids: torch.Tensor) -> torch.Tensor:
    """Append 29871 as ``predict_action`` does (unless it is already there)."""
    if bool(torch.all(input_ids[:, -1] == EMPTY_TOKEN)):
        return input_ids
    return torch.cat([input_ids, torch.full_like(input_ids[:, :1], EMPTY_TOKEN)], dim=1)


def frames_to_pixel_values(rgb: torch.Tensor) -> torch.Tensor:
    """(views, 3, H, W) RGB in [0, 1] -> OpenVLA-normalised (1, 6*views, H, W)."""
    mean = torch.tensor(IMAGENET_MEAN)[:, None, None]
    std = torch.tensor(IMAGENET_STD)[:, None, None]
    chans = [torch.cat([(v - mean) / std, (v - 0.5) / 0.5]) for v in rgb]
    return torch.cat(chans)[None]


def images_to_frames(images: np.ndarray | Iterable[np.ndarray]) -> torch.Tensor:
    """uint8 images (views, H, W, 3) (array or list) -> (views, 3, H, W) float RGB in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(np.stack(list(images)))).permute(0, 3, 1, 2).float() / 255.0


def frames_to_images(frames: torch.Tensor) -> np.ndarray:
    """(views, 3, H, W) float RGB in [0, 1] -> uint8 images (views, H, W, 3)."""
    return (frames.detach().float().cpu().clamp(0, 1).permute(0, 2, 3, 1).numpy() * 255).round().astype(np.uint8)
