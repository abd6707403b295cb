"""The public LIBERO evaluation protocol of OpenVLA / OpenVLA-OFT, as constants and pure functions.

Suites and their step limits, the 10 no-op wait steps, seeds, the image pipeline (rotate 180,
JPEG round trip, Lanczos resize to 224, 90 % area center crop) and the gripper post-processing
(``2x - 1``, sign, invert). Pure numpy / PIL: importable without the simulator.

The reference pipeline uses TensorFlow (``tf.image.encode_jpeg`` quality 95, ``resize`` lanczos3
with antialias, ``crop_and_resize`` bilinear). Here JPEG and Lanczos go through PIL (same codec
and quality, same Lanczos-3 antialiased kernel; pixel values can differ by a few levels), and the
crop reimplements ``crop_and_resize`` + ``convert_image_dtype`` exactly. Pillow is imported only
when an image is processed.
"""

from __future__ import annotations

import io
import math
import random
from dataclasses import dataclass

import numpy as np

from ..errors import JNDPatchError

WAIT_STEPS = 10  # no-op steps while objects settle after set_init_state
DUMMY_ACTION = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0)  # gripper -1: open
ENV_SEED = 0  # env.seed(0) for every task
EVAL_SEED = 7  # the scripts' --seed default (numpy, torch, random)
ENV_RESOLUTION = 256  # camera_heights / camera_widths
MODEL_RESOLUTION = 224
CROP_SCALE = 0.9  # area fraction kept by the center crop
JPEG_QUALITY = 95  # tf.image.encode_jpeg default
TRIALS_PER_TASK = 50
PRIMARY_CAMERA = "agentview_image"
WRIST_CAMERA = "robot0_eye_in_hand_image"


@dataclass(frozen=True)
class SuiteSpec:
    name: str
    label: str  # column name in the paper's tables
    max_steps: int  # policy steps after the wait steps


SUITES: dict[str, SuiteSpec] = {
    s.name: s
    for s in (
        SuiteSpec("libero_spatial", "Spatial", 220),
        SuiteSpec("libero_object", "Object", 280),
        SuiteSpec("libero_goal", "Goal", 300),
        SuiteSpec("libero_10", "Long", 520),
    )
}


def suite_spec(name: str) -> SuiteSpec:
    """The suite's spec; unknown names are refused with the list of known ones."""
    if name not in SUITES:
        raise JNDPatchError(f"unknown LIBERO suite {name!r}; use one of {sorted(SUITES)}")
    return SUITES[name]


def set_seed(seed: int) -> None:
    """Seed python, numpy and torch as the public scripts do (``set_seed_everywhere``)."""
    import torch

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    if torch.cuda.is_available():
        torch.cuda.manual_seed_all(seed)


# ---- images ---------------------------------------------------------------------------------
def _check_image(img: np.ndarray) -> np.ndarray:
    if not isinstance(img, np.ndarray) or img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise JNDPatchError(
            f"expected an (H, W, 3) uint8 camera image, got {getattr(img, 'shape', type(img))} "
            f"{getattr(img, 'dtype', '')}"
        )
    return img


def rotate_180(img: np.ndarray) -> np.ndarray:
    """LIBERO renders upside down relative to the training data."""
    return np.ascontiguousarray(_check_image(img)[::-1, ::-1])


def jpeg_round_trip(img: np.ndarray, quality: int = JPEG_QUALITY) -> np.ndarray:
    """Encode and decode as JPEG, as the RLDS dataset builder did for the training images."""
    from PIL import Image  # Pillow comes with the ``libero`` extra

    buf = io.BytesIO()
    Image.fromarray(_check_image(img)).save(buf, format="JPEG", quality=quality)
    buf.seek(0)
    return np.asarray(Image.open(buf).convert("RGB"))


def resize_lanczos(img: np.ndarray, size: int = MODEL_RESOLUTION) -> np.ndarray:
    from PIL import Image

    if img.shape[:2] == (size, size):
        return img
    return np.asarray(Image.fromarray(_check_image(img)).resize((size, size), Image.Resampling.LANCZOS))


def center_crop(img: np.ndarray, crop_scale: float = CROP_SCALE, size: int = MODEL_RESOLUTION) -> np.ndarray:
    """Keep the central ``crop_scale`` of the area and resize back to ``size`` (bilinear).

    Exactly ``tf.image.crop_and_resize`` on the box ``[(1-s)/2, (1-s)/2, (1+s)/2, (1+s)/2]``,
    ``s = sqrt(crop_scale)``, of the float image in [0, 1], then ``convert_image_dtype`` back to
    uint8 (multiply by 255.5, truncate).
    """
    x = _check_image(img).astype(np.float32) / 255.0
    side = math.sqrt(crop_scale)
    lo, hi = (1 - side) / 2, (1 + side) / 2

    def coords(n_in: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        pos = lo * (n_in - 1) + np.arange(size) * (hi - lo) * (n_in - 1) / (size - 1)
        i0 = np.floor(pos).astype(np.int64)
        i1 = np.minimum(i0 + 1, n_in - 1)
        return i0, i1, (pos - i0).astype(np.float32)

    y0, y1, fy = coords(x.shape[0])
    x0, x1, fx = coords(x.shape[1])
    top = x[y0][:, x0] * (1 - fx)[None, :, None] + x[y0][:, x1] * fx[None, :, None]
    bottom = x[y1][:, x0] * (1 - fx)[None, :, None] + x[y1][:, x1] * fx[None, :, None]
    out = top * (1 - fy)[:, None, None] + bottom * fy[:, None, None]
    return np.clip(np.clip(out, 0.0, 1.0) * 255.5, 0, 255).astype(np.uint8)


def preprocess_image(raw: np.ndarray, *, crop: bool = True) -> np.ndarray:
    """Camera image from the simulator -> the (224, 224, 3) uint8 image the model sees."""
    img = resize_lanczos(jpeg_round_trip(rotate_180(raw)))
    return center_crop(img) if crop else img


# ---- actions and proprio --------------------------------------------------------------------
def postprocess_gripper(actions: np.ndarray) -> np.ndarray:
    """Model gripper convention (0 close .. 1 open) -> LIBERO's (-1 open, +1 close).

    ``normalize_gripper_action(binarize=True)`` (``2x - 1``, then sign) followed by
    ``invert_gripper_action``, on the last dimension of each action; returns a copy.
    """
    a = np.array(actions, dtype=np.float64, copy=True)
    if a.ndim not in (1, 2) or a.shape[-1] != 7:
        raise JNDPatchError(f"expected a (7,) action or a (chunk, 7) action chunk, got shape {a.shape}")
    a[..., -1] = -np.sign(2.0 * a[..., -1] - 1.0)
    return a


def quat_to_axis_angle(quat: np.ndarray) -> np.ndarray:
    """(x, y, z, w) quaternion -> axis-angle 3-vector (robosuite's ``quat2axisangle``)."""
    q = np.asarray(quat, dtype=np.float64).copy()
    q[3] = min(max(q[3], -1.0), 1.0)
    den = math.sqrt(1.0 - q[3] * q[3])
    if math.isclose(den, 0.0):
        return np.zeros(3)
    return q[:3] * 2.0 * math.acos(q[3]) / den


def proprio_state(obs: dict) -> np.ndarray:
    """The 8-d OFT proprio state: eef position, eef axis-angle, 2 gripper joint positions."""
    return np.concatenate([
        np.asarray(obs["robot0_eef_pos"], dtype=np.float64),
        quat_to_axis_angle(obs["robot0_eef_quat"]),
        np.asarray(obs["robot0_gripper_qpos"], dtype=np.float64),
    ])


def camera_images(obs: dict, views: int) -> list[np.ndarray]:
    """Raw camera images a policy with ``views`` views reads (primary, then wrist)."""
    if views not in (1, 2):
        raise JNDPatchError(f"LIBERO policies read 1 (agentview) or 2 (+ wrist) views, not {views}")
    keys = (PRIMARY_CAMERA, WRIST_CAMERA)[:views]
    return [obs[k] for k in keys]
