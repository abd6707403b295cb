"""Behaviour-cloning data: LIBERO demonstration HDF5 files -> one preprocessed, memory-mapped cache.

Frames go through the rollouts' own pipeline once (rotate 180, JPEG, Lanczos to 224; the 90 %
crop is left to training, which crops at random, and to evaluation, which crops the centre as
the rollout does) and are stored uint8 in ``frames.npy`` (N, views, 224, 224, 3), memory-mapped
so two training processes share one copy in the page cache. Actions are stored as the model
predicts them: arm dims as recorded, the gripper as the data convention 0 = close .. 1 = open
(``jnd_patch.libero.hdf5``, the home of the file layout, its conventions and its checks).
Demonstrations are split by whole episodes: the held-out ones never enter training.
"""

from __future__ import annotations

import json
import os
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..errors import DemoFileError, JNDPatchError
from ..families.openvla import frames_to_pixel_values
from ..libero import hdf5, protocol
from ..libero.splits import demo_files, usable_demos

CACHE_FORMAT = "bc-cache/1"
SIDE = protocol.MODEL_RESOLUTION


@dataclass
class DemoCache:
    """The cache's arrays; ``frames`` is a read-only memory map."""

    root: Path
    frames: np.ndarray | StackedFrames  # (N, views, 224, 224, 3) uint8, uncropped
    actions: np.ndarray  # (N, 7) float32, gripper 0 = close .. 1 = open
    proprio: np.ndarray  # (N, 8) float32: eef pos, axis-angle, gripper qpos
    episode: np.ndarray  # (N,) int64
    step: np.ndarray  # (N,) int64
    instructions: list[str]  # per episode
    meta: dict
    report: hdf5.DemoReport | None = None  # what build_cache kept and skipped (None: loaded with load_cache)

    @property
    def num_episodes(self) -> int:
        return len(self.instructions)

    def episode_rows(self, episodes: np.ndarray) -> np.ndarray:
        return np.flatnonzero(np.isin(self.episode, episodes))

    def chunk(self, rows: np.ndarray, length: int) -> np.ndarray:
        """Actions ``t .. t+length-1`` of each row's episode, the last action repeated past its end."""
        rows = np.asarray(rows)
        end = np.searchsorted(self.episode, self.episode[rows], side="right") - 1  # episodes are contiguous
        idx = np.minimum(rows[:, None] + np.arange(length)[None], end[:, None])
        return self.actions[idx]


def build_cache(demos: str | os.PathLike, cache_dir: str | os.PathLike, views: int = 2,
                progress: bool = True) -> DemoCache:
    """Preprocess every usable demonstration once; reused while the set of demonstrations is unchanged.

    Malformed files raise DemoFileError; torn, empty or non-finite demonstrations are skipped with a
    DemoFileWarning. ``report`` of the returned cache counts what was kept and why the rest was not
    (printed in one line when ``progress``).
    """
    files = demo_files(demos)
    rows, report = usable_demos(files, views)
    report.announce(echo=progress)
    if not rows:
        raise DemoFileError(f"no usable demonstrations in {demos}: {report.line()}")
    key = [[p.name, n, t] for p, n, t, _ in rows]
    root = Path(cache_dir)
    if not _is_current(root, key, views):
        root.mkdir(parents=True, exist_ok=True)
        with _exclusive(root / ".lock", echo=progress):  # a second trainer waits, then reuses this build
            if not _is_current(root, key, views):
                _write_cache(root, files, rows, key, views, progress)
    return replace(load_cache(root), report=report)


def _is_current(root: Path, key: list, views: int) -> bool:
    meta_path = root / "meta.json"
    if not meta_path.exists():
        return False
    meta = json.loads(meta_path.read_text())
    return meta.get("format") == CACHE_FORMAT and meta.get("demos") == key and meta.get("views") >= views


@contextmanager
def _exclusive(path: Path, echo: bool):
    """An exclusive ``flock`` on ``path`` for the block: two processes never build one cache at once
    (the second would truncate the first's memory-mapped frames under it)."""
    import fcntl

    with open(path, "a") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if echo:
                print(f"waiting for another process building {path.parent} ...", flush=True)
            fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _write_cache(root: Path, files: list[Path], rows: list, key: list, views: int, progress: bool) -> None:
    from tqdm.auto import tqdm

    meta_path = root / "meta.json"
    meta_path.unlink(missing_ok=True)  # written last: a torn build is rebuilt
    total = sum(t for _, _, t, _ in rows)
    frames = np.lib.format.open_memmap(root / "frames.npy", mode="w+", dtype=np.uint8,
                                       shape=(total, views, SIDE, SIDE, 3))
    actions = np.empty((total, hdf5.ACTION_DIM), np.float32)
    proprio = np.empty((total, hdf5.PROPRIO_DIM), np.float32)
    episode = np.empty(total, np.int64)
    step = np.empty(total, np.int64)
    instructions = []
    at = 0
    bar = tqdm(total=total, unit="frame", desc="cache", disable=not progress)
    for e, (p, name, t, text) in enumerate(rows):
        with hdf5.open_demos(p) as f:
            g = f["data"][name]
            for v in range(views):
                cam = g["obs"][hdf5.VIEW_KEYS[v]]
                for i in range(t):
                    frames[at + i, v] = protocol.preprocess_image(np.asarray(cam[i]), crop=False)
            a = np.asarray(g["actions"], dtype=np.float32)
            a[:, -1] = hdf5.data_gripper(a[:, -1])
            actions[at : at + t] = a
            proprio[at : at + t] = hdf5.read_proprio(g["obs"], f"{p}:{name}", required=True)
        episode[at : at + t] = e
        step[at : at + t] = np.arange(t)
        instructions.append(text)
        at += t
        bar.update(t)
    bar.close()
    frames.flush()
    del frames
    np.save(root / "actions.npy", actions)
    np.save(root / "proprio.npy", proprio)
    np.save(root / "episode.npy", episode)
    np.save(root / "step.npy", step)
    meta = {"format": CACHE_FORMAT, "demos": key, "views": views, "instructions": instructions,
            "files": [p.name for p in files], "frames": total}
    meta_path.write_text(json.dumps(meta))


def load_cache(root: str | os.PathLike) -> DemoCache:
    root = Path(root)
    meta = json.loads((root / "meta.json").read_text())
    return DemoCache(root=root, frames=np.load(root / "frames.npy", mmap_mode="r"),
                     actions=np.load(root / "actions.npy"), proprio=np.load(root / "proprio.npy"),
                     episode=np.load(root / "episode.npy"), step=np.load(root / "step.npy"),
                     instructions=list(meta["instructions"]), meta=meta)


class StackedFrames:
    """Row-indexed frames of several caches, one after another, without copying their memory maps."""

    def __init__(self, parts: list[np.ndarray]) -> None:
        self.parts = parts
        self.starts = np.cumsum([0] + [len(p) for p in parts])
        self.shape = (int(self.starts[-1]), *parts[0].shape[1:])

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, rows) -> np.ndarray:
        rows = np.atleast_1d(np.asarray(rows))
        part = np.searchsorted(self.starts, rows, side="right") - 1
        out = np.empty((len(rows), *self.shape[1:]), dtype=self.parts[0].dtype)
        for k in np.unique(part):
            at = part == k
            out[at] = self.parts[k][rows[at] - self.starts[k]]
        return out


def with_extra(main: DemoCache, extra: DemoCache) -> DemoCache:
    """``main`` followed by ``extra`` (e.g. expert-takeover demonstrations): one cache for training.

    ``meta["main_episodes"]`` counts ``main``'s episodes, the only ones the held-out split draws
    from, so the split (and the held-out demonstrations) stay those of ``main`` alone.
    """
    if extra.frames.shape[1:] != main.frames.shape[1:]:
        raise JNDPatchError(f"extra demonstrations cached as {extra.frames.shape[1:]} frames, the main ones as "
                            f"{main.frames.shape[1:]}: build both caches with the same views")
    meta = {**main.meta, "demos": main.meta["demos"] + extra.meta["demos"], "main_episodes": main.num_episodes,
            "extra_files": extra.meta["files"], "extra_demos": extra.num_episodes}
    return DemoCache(root=main.root, frames=StackedFrames([main.frames, extra.frames]),
                     actions=np.concatenate([main.actions, extra.actions]),
                     proprio=np.concatenate([main.proprio, extra.proprio]),
                     episode=np.concatenate([main.episode, extra.episode + main.num_episodes]),
                     step=np.concatenate([main.step, extra.step]),
                     instructions=main.instructions + extra.instructions, meta=meta, report=main.report)


def split_episodes(n: int, heldout: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train, held-out) episode ids: a seeded random ``heldout`` fraction (at least one) is held out."""
    if not 0 < heldout < 1 or n < 2:
        raise JNDPatchError(f"need at least 2 demonstrations and 0 < heldout < 1; got {n} and {heldout}")
    order = np.random.default_rng(seed).permutation(n)
    k = max(1, round(heldout * n))
    return np.sort(order[k:]), np.sort(order[:k])


# ---- images -------------------------------------------------------------------------------
def random_crop(frames: torch.Tensor, gen: torch.Generator, scale: float = protocol.CROP_SCALE) -> torch.Tensor:
    """(B, V, 3, H, W) -> a random ``scale``-area square crop per image, resized back (OpenVLA's augmentation)."""
    b, v, c, h, w = frames.shape
    side = int(round(h * scale**0.5))
    flat = frames.reshape(b * v, c, h, w)
    ys = torch.randint(0, h - side + 1, (b * v,), generator=gen).tolist()
    xs = torch.randint(0, w - side + 1, (b * v,), generator=gen).tolist()
    crops = torch.stack([flat[i, :, y : y + side, x : x + side] for i, (y, x) in enumerate(zip(ys, xs, strict=True))])
    out = F.interpolate(crops, size=(h, w), mode="bilinear", align_corners=False, antialias=False)
    return out.reshape(b, v, c, h, w)


def colour_jitter(frames: torch.Tensor, gen: torch.Generator, strength: float = 0.1) -> torch.Tensor:
    """Per-image brightness and contrast in [1 - s, 1 + s] (light, as OpenVLA's augmentation)."""
    b, v = frames.shape[:2]
    bright = 1 + strength * (2 * torch.rand(b, v, 1, 1, 1, generator=gen) - 1)
    contrast = 1 + strength * (2 * torch.rand(b, v, 1, 1, 1, generator=gen) - 1)
    mean = frames.mean(dim=(2, 3, 4), keepdim=True)
    return ((frames - mean) * contrast + mean * bright).clamp(0, 1)


def center_cropped(frames_u8: np.ndarray) -> np.ndarray:
    """The rollout's centre crop on cached (uncropped) frames: (..., 224, 224, 3) uint8."""
    flat = frames_u8.reshape(-1, SIDE, SIDE, 3)
    return np.stack([protocol.center_crop(np.asarray(f)) for f in flat]).reshape(frames_u8.shape)


def to_pixel_values(frames: torch.Tensor) -> torch.Tensor:
    """(B, V, 3, H, W) RGB in [0, 1] -> (B, 6 V, H, W) OpenVLA-normalised ``pixel_values``."""
    return torch.cat([frames_to_pixel_values(f) for f in frames])


def frames_tensor(frames_u8: np.ndarray) -> torch.Tensor:
    """(B, V, H, W, 3) uint8 -> (B, V, 3, H, W) float in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(frames_u8)).permute(0, 1, 4, 2, 3).float() / 255.0


__all__ = ["DemoCache", "StackedFrames", "build_cache", "center_cropped", "colour_jitter", "frames_tensor",
           "load_cache", "random_crop", "split_episodes", "to_pixel_values", "with_extra"]
