"""Observation shards for estimator training: written once, streamed during training.

A shard is one ``.safetensors`` file (never pickle): tensors ``frames`` (n, views, 224,
224, 3) uint8 (the frames as the model sees them, before the processor), ``episode`` and
``step`` (n,) int64, optionally ``proprio`` (n, P) float32 (raw robot state: eef position,
axis-angle, gripper qpos; the policy normalises it); the metadata holds the format tag, the
per-row instructions (JSON) and a free-form description of where the data came from. LIBERO
rollouts (``collect``) and LIBERO demonstration HDF5 files (:func:`convert_libero_hdf5`)
produce the same shards.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file
from torch.utils.data import IterableDataset, get_worker_info

from ..errors import JNDPatchError
from ..libero import hdf5

FRAME_SIZE = 224
# Each jnd-patch container has its own metadata key (estimator files: "jnd_patch.format").
FORMAT_KEY = "jnd_patch.observations"
FORMAT = "1"
LEGACY_FORMAT = ("jnd_patch.format", "observations/1")  # shards written before the key was split off
SHARD_GLOB = "*.safetensors"


@dataclass
class ObservationSample:
    """One stored observation."""

    frames: np.ndarray  # (views, 224, 224, 3) uint8
    instruction: str
    proprio: np.ndarray | None  # (P,) float32
    episode: int
    step: int


def _as_frames(frames: np.ndarray | torch.Tensor) -> np.ndarray:
    arr = frames.detach().cpu().numpy() if isinstance(frames, torch.Tensor) else np.asarray(frames)
    if arr.ndim == 3:
        arr = arr[None]
    if arr.dtype != np.uint8 or arr.ndim != 4 or arr.shape[1:] != (FRAME_SIZE, FRAME_SIZE, 3):
        raise JNDPatchError(
            f"frames must be uint8 (views, {FRAME_SIZE}, {FRAME_SIZE}, 3) (or one such view), got "
            f"{arr.dtype} {arr.shape}; resize to {FRAME_SIZE} px as the policy sees the frame"
        )
    return np.ascontiguousarray(arr)


class ShardWriter:
    """Buffer observations and write a shard every ``shard_size`` of them (``shard-00000.safetensors``, ...)."""

    def __init__(self, out_dir: str | os.PathLike, shard_size: int = 256, description: dict | None = None) -> None:
        if shard_size < 1:
            raise JNDPatchError(f"shard_size must be >= 1, got {shard_size}")
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        existing = sorted(self.out_dir.glob(SHARD_GLOB))
        if existing:
            raise JNDPatchError(
                f"{self.out_dir} already holds shards ({existing[0].name}, ...); write to an empty directory"
            )
        self.shard_size = shard_size
        self.description = dict(description or {})
        self.paths: list[Path] = []
        self._rows: list[ObservationSample] = []
        self._views: int | None = None
        self._proprio_dim: int | None = -1  # -1: not seen yet; None: no proprio

    def add(self, frames: np.ndarray | torch.Tensor, instruction: str, proprio: np.ndarray | None = None, *,
            episode: int, step: int) -> None:
        arr = _as_frames(frames)
        if not isinstance(instruction, str) or not instruction.strip():
            raise JNDPatchError("each observation needs its language instruction (a non-empty string)")
        prop = None if proprio is None else np.asarray(proprio, dtype=np.float32).reshape(-1)
        if self._views is None:
            self._views = arr.shape[0]
            self._proprio_dim = None if prop is None else prop.shape[0]
        if arr.shape[0] != self._views:
            raise JNDPatchError(f"all observations need {self._views} view(s), got {arr.shape[0]}")
        if (None if prop is None else prop.shape[0]) != self._proprio_dim:
            raise JNDPatchError(f"all observations need the same proprio size ({self._proprio_dim}), got "
                                f"{None if prop is None else prop.shape[0]}")
        self._rows.append(ObservationSample(arr, instruction, prop, int(episode), int(step)))
        if len(self._rows) >= self.shard_size:
            self.flush()

    def flush(self) -> None:
        if not self._rows:
            return
        rows, self._rows = self._rows, []
        tensors = {
            "frames": torch.from_numpy(np.ascontiguousarray(np.stack([r.frames for r in rows]))),
            "episode": torch.tensor([r.episode for r in rows], dtype=torch.int64),
            "step": torch.tensor([r.step for r in rows], dtype=torch.int64),
        }
        if self._proprio_dim is not None:
            tensors["proprio"] = torch.from_numpy(np.stack([r.proprio for r in rows]))
        meta = {FORMAT_KEY: FORMAT, "instructions": json.dumps([r.instruction for r in rows]),
                "description": json.dumps(self.description, sort_keys=True)}
        path = self.out_dir / f"shard-{len(self.paths):05d}.safetensors"
        save_file(tensors, os.fspath(path), metadata=meta)
        self.paths.append(path)

    def close(self) -> list[Path]:
        self.flush()
        return list(self.paths)

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def list_shards(source: str | os.PathLike | Sequence[str | os.PathLike]) -> list[Path]:
    """Shard files of a directory (sorted), a single file, or a list of either."""
    if isinstance(source, (str, os.PathLike)):
        source = [source]
    paths: list[Path] = []
    for s in source:
        p = Path(s)
        if p.is_dir():
            paths.extend(sorted(p.glob(SHARD_GLOB)))
        elif p.is_file():
            paths.append(p)
        else:
            raise JNDPatchError(f"observation shards: {p} is neither a directory nor a file")
    if not paths:
        raise JNDPatchError(f"no observation shards ({SHARD_GLOB}) in {[os.fspath(s) for s in source]}; "
                            "write them with `python -m jnd_patch.training.collect` or convert_libero_hdf5")
    return paths


def _open_meta(path: Path) -> dict:
    try:
        with safe_open(os.fspath(path), framework="pt") as f:
            meta = f.metadata() or {}
    except (SafetensorError, OSError, ValueError) as exc:
        raise JNDPatchError(f"{path} is not a readable safetensors shard ({exc})") from exc
    if meta.get(FORMAT_KEY) != FORMAT and meta.get(LEGACY_FORMAT[0]) != LEGACY_FORMAT[1]:
        raise JNDPatchError(f"{path} is not a jnd-patch observation shard (metadata lacks {FORMAT_KEY}={FORMAT})")
    return meta


def read_shard(path: str | os.PathLike) -> list[ObservationSample]:
    """Every observation of one shard, in the order written."""
    path = Path(path)
    meta = _open_meta(path)
    with safe_open(os.fspath(path), framework="np") as f:
        keys = set(f.keys())
        frames, episode, step = f.get_tensor("frames"), f.get_tensor("episode"), f.get_tensor("step")
        proprio = f.get_tensor("proprio") if "proprio" in keys else None
    instructions = json.loads(meta["instructions"])
    if len(instructions) != len(frames):
        raise JNDPatchError(f"{path}: {len(frames)} frames but {len(instructions)} instructions (corrupt shard)")
    return [ObservationSample(frames[i], instructions[i], None if proprio is None else proprio[i],
                              int(episode[i]), int(step[i])) for i in range(len(frames))]


def describe_shards(source: str | os.PathLike | Sequence[str | os.PathLike]) -> dict:
    """What a training run records about its data: files, rows, views, and the writers' descriptions."""
    paths = list_shards(source)
    rows, descriptions, views = 0, [], set()
    for p in paths:
        meta = _open_meta(p)
        with safe_open(os.fspath(p), framework="np") as f:
            shape = f.get_slice("frames").get_shape()
        rows += shape[0]
        views.add(shape[1])
        desc = json.loads(meta.get("description", "{}"))
        if desc not in descriptions:
            descriptions.append(desc)
    return {"shards": len(paths), "observations": rows, "views": sorted(views),
            "root": os.path.commonpath([os.fspath(p.resolve()) for p in paths]), "sources": descriptions}


class ShardDataset(IterableDataset):
    """Streams :class:`ObservationSample` s, one shard in memory at a time.

    ``shuffle`` permutes the shard order and the rows within each shard (seeded, new order
    per epoch); ``loop`` repeats forever. Under data parallelism each of ``world_size`` ranks
    (and each DataLoader worker) takes every ``world_size``-th observation of the stream.
    """

    def __init__(self, source: str | os.PathLike | Sequence[str | os.PathLike], *, shuffle: bool = True,
                 seed: int = 0, loop: bool = False, rank: int = 0, world_size: int = 1) -> None:
        super().__init__()
        if not 0 <= rank < world_size:
            raise JNDPatchError(f"rank {rank} is not in 0..{world_size - 1}")
        self.paths = list_shards(source)
        self.shuffle, self.seed, self.loop = shuffle, seed, loop
        self.rank, self.world_size = rank, world_size

    def __iter__(self) -> Iterator[ObservationSample]:
        info = get_worker_info()
        workers, worker = (1, 0) if info is None else (info.num_workers, info.id)
        stride, offset = self.world_size * workers, self.rank * workers + worker
        epoch, counter = 0, 0
        while True:
            rng = np.random.default_rng(self.seed + epoch)
            order = rng.permutation(len(self.paths)) if self.shuffle else range(len(self.paths))
            for i in order:
                rows = read_shard(self.paths[i])
                for j in rng.permutation(len(rows)) if self.shuffle else range(len(rows)):
                    if counter % stride == offset:
                        yield rows[j]
                    counter += 1
            epoch += 1
            if not self.loop:
                return


def episodes(samples: Iterable[ObservationSample]) -> list[list[ObservationSample]]:
    """Group observations by episode (first-seen order), each sorted by step."""
    groups: dict[int, list[ObservationSample]] = {}
    for s in samples:
        groups.setdefault(s.episode, []).append(s)
    return [sorted(g, key=lambda s: s.step) for g in groups.values()]


# ---- LIBERO demonstration files -----------------------------------------------------------
class DemoObservations(Iterator[ObservationSample]):
    """The observations of a file's kept demonstrations, with the scan that chose them (``report``)."""

    def __init__(self, report: hdf5.DemoReport, rows: Iterator[ObservationSample]) -> None:
        self.report = report
        self._rows = rows

    def __next__(self) -> ObservationSample:
        return next(self._rows)


def read_libero_hdf5(path: str | os.PathLike, *, views: int = 1, instruction: str | None = None,
                     every: int = 1, episode_offset: int = 0, crop: bool = True,
                     demos: Sequence[int] | None = None) -> DemoObservations:
    """Observations of a LIBERO demonstration file (``data/demo_i/obs/...``), demo by demo.

    Views: ``agentview_rgb`` (primary) and, for ``views=2``, ``eye_in_hand_rgb`` (wrist).
    Proprio: ``ee_states`` (eef position + axis-angle; or ``ee_pos`` + ``ee_ori``) followed by
    ``gripper_states`` (8 values, OFT's proprio), when present. The instruction comes from the
    file's ``problem_info`` attribute, else from its name. ``every`` keeps every k-th step;
    episode ids are ``episode_offset + demo index``. Images go through the rollouts' own
    preprocessing (``jnd_patch.libero.preprocess_image``: rotate 180, JPEG, Lanczos to 224,
    ``crop``: the 90 % center crop), so demo frames and collected frames look alike. ``demos``
    keeps only these demo indices (``demo_i``), e.g. a policy's training split, so held-out
    demonstrations stay unseen. The file is checked when called (``jnd_patch.libero.hdf5.scan_file``):
    a malformed one raises DemoFileError; torn, empty or non-finite demonstrations are skipped with
    a DemoFileWarning, and the returned iterator's ``report`` counts what was kept and why.
    """
    if views not in (1, 2) or every < 1:
        raise JNDPatchError(f"views must be 1 or 2 and every >= 1, got views={views}, every={every}")
    scan = hdf5.scan_file(path, views=views, instruction=instruction)
    if demos is not None:
        scan = scan.select(demos)
    report = hdf5.DemoReport([scan])
    report.announce()
    return DemoObservations(report, _observations(scan, views, every, episode_offset, crop))


def _observations(scan: hdf5.FileScan, views: int, every: int, offset: int, crop: bool) -> Iterator[ObservationSample]:
    from ..libero.protocol import preprocess_image

    with hdf5.open_demos(scan.path) as f:
        for name in scan.kept:
            obs = f["data"][name]["obs"]
            cams = [obs[v] for v in hdf5.VIEW_KEYS[:views]]
            proprio = hdf5.read_proprio(obs, f"{scan.path}:{name}")
            for t in range(0, cams[0].shape[0], every):
                frames = np.stack([preprocess_image(np.asarray(c[t]), crop=crop) for c in cams])
                prop = None if proprio is None else proprio[t]
                yield ObservationSample(frames, scan.instruction, prop, offset + hdf5.demo_index(name), t)


def convert_libero_hdf5(paths: Sequence[str | os.PathLike], out_dir: str | os.PathLike, *, views: int = 1,
                        every: int = 1, crop: bool = True, shard_size: int = 256,
                        demos: Sequence[int] | Mapping[str, Sequence[int]] | None = None) -> list[Path]:
    """LIBERO demonstration files -> observation shards (episode ids unique across files).

    ``demos``: keep only these demo indices of every file (see :func:`read_libero_hdf5`), or per
    file name (``policy_data.by_file`` of a policy's split; a file not named keeps none). Every
    file is checked before a shard is written, and files of one task must agree on its
    instruction (``jnd_patch.libero.hdf5.check_tasks``); skipped demonstrations are warned about
    and listed in the shards' description (``skipped``: ``"<file>:<demo>" -> reason``).
    """
    if views not in (1, 2) or every < 1:
        raise JNDPatchError(f"views must be 1 or 2 and every >= 1, got views={views}, every={every}")
    scans = [hdf5.scan_file(p, views=views) for p in paths]
    if isinstance(demos, Mapping):
        scans = [s.select(demos.get(Path(s.path).name, ())) for s in scans]
    elif demos is not None:
        scans = [s.select(demos) for s in scans]
    hdf5.check_tasks(scans)
    report = hdf5.DemoReport(scans)
    report.announce()
    if isinstance(demos, Mapping):
        picked = {k: sorted(int(i) for i in v) for k, v in demos.items()}
    else:
        picked = None if demos is None else sorted(int(i) for i in demos)
    desc = {"source": "libero-hdf5", "files": [Path(p).name for p in paths], "views": views, "every": every,
            "crop": crop, "demos": picked}
    if report.skipped:
        desc["skipped"] = report.skipped
    offset = 0
    with ShardWriter(out_dir, shard_size=shard_size, description=desc) as writer:
        for scan in scans:
            top = -1
            for s in _observations(scan, views, every, offset, crop):
                writer.add(s.frames, s.instruction, s.proprio, episode=s.episode, step=s.step)
                top = max(top, s.episode)
            offset = top + 1 if top >= offset else offset
    return writer.paths


__all__ = [
    "FRAME_SIZE",
    "DemoObservations",
    "ObservationSample",
    "ShardDataset",
    "ShardWriter",
    "convert_libero_hdf5",
    "describe_shards",
    "episodes",
    "list_shards",
    "read_libero_hdf5",
    "read_shard",
]
