"""What both trainers run on: the accelerator, the LR schedule, and checkpoints that survive a kill.

A checkpoint is several files (weights, config / provenance, optimizer state) that must change
together. :func:`commit` takes them staged beside their targets, fsyncs them, records the moves
in a journal and only then replaces the targets; :func:`recover` finishes a journaled commit a
kill interrupted and drops unjournaled leftovers. So a kill at any point leaves the previous
checkpoint or the new one, never a mix. The optimizer-state file also holds the step and every
process's RNG state (safetensors + JSON metadata, never pickle), so a resumed run draws what the
uninterrupted run would have drawn and ends on the same weights. :func:`check_resume` refuses to
continue a checkpoint on other data, layout, model or run settings.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import random
import shutil
import sys
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save_file
from torch import nn

from ..errors import JNDPatchError

try:
    from accelerate import Accelerator
    from accelerate.utils import gather_object, set_seed
except ImportError as exc:  # pragma: no cover - the [train] extra installs it
    raise ImportError("training needs accelerate: pip install 'jnd-patch[train]'") from exc

OPTIM_FORMAT_KEY = "jnd_patch.optimizer"
OPTIM_FORMAT = "adamw/1"
STATE_KEY = "jnd_patch.training_state"  # step, per-process RNG (JSON part), the trainer's extra state
# "<point>:<n>": sleep at that point of this process's n-th commit, so a test can kill -9 a save in progress
PAUSE_ENV = "JND_PATCH_TEST_PAUSE"
_commits = [0]


def make_accelerator(cpu: bool) -> Accelerator:
    """The trainers' accelerator: one process as is, data-parallel under ``accelerate launch``."""
    return Accelerator(cpu=cpu)


def seed_everything(seed: int) -> None:
    """Every generator of this process (python, numpy, torch, CUDA) from ``seed``, as accelerate seeds them."""
    set_seed(seed)


def warmup_cosine(step: int, lr: float, warmup: int, steps: int) -> float:
    """Linear warmup to ``lr`` over ``warmup`` steps, then a cosine to 0 at ``steps`` (``step`` from 0)."""
    if step < warmup:
        return lr * (step + 1) / warmup
    t = (step - warmup) / max(1, steps - warmup)
    return lr * 0.5 * (1 + math.cos(math.pi * min(1.0, t)))


# ---- RNG state ----------------------------------------------------------------------------
def rng_state(device: torch.device) -> dict[str, Any]:
    """This process's python, numpy, torch (and CUDA) generator states."""
    name, keys, pos, has_gauss, gauss = np.random.get_state()
    return {"python": random.getstate(), "numpy": [name, keys.tolist(), pos, has_gauss, gauss],
            "torch": torch.get_rng_state(),
            "cuda": torch.cuda.get_rng_state(device) if device.type == "cuda" else None}


def set_rng_state(state: Mapping[str, Any], device: torch.device) -> None:
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(state["torch"])
    if state.get("cuda") is not None and device.type == "cuda":
        torch.cuda.set_rng_state(state["cuda"], device)


def gather_rng(acc: Accelerator) -> list[dict[str, Any]]:
    """Every process's :func:`rng_state`, by process index (a collective: call it on all of them)."""
    return gather_object([rng_state(acc.device)])


# ---- optimizer + training state as safetensors -------------------------------------------
@dataclass
class TrainingState:
    """What a checkpoint needs beyond weights and optimizer to resume bit-identically."""

    step: int
    rng: list[dict[str, Any]] | None = None  # per process; None in files written before it was kept
    extra: dict[str, Any] = field(default_factory=dict)  # JSON the trainer keeps (e.g. its sampler's state)


def save_training_state(path: str | os.PathLike, opt: torch.optim.Optimizer, state: TrainingState) -> None:
    """Optimizer tensors + its scalars / param groups as JSON metadata, with the step, RNG and extra."""
    sd = opt.state_dict()
    tensors, scalars = {}, {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            if isinstance(v, torch.Tensor):
                tensors[f"{pid}.{k}"] = v.detach().cpu().contiguous()
            else:
                scalars[f"{pid}.{k}"] = v
    rng_json = []
    for rank, r in enumerate(state.rng or []):
        tensors[f"rng.{rank}.torch"] = r["torch"]
        if r.get("cuda") is not None:
            tensors[f"rng.{rank}.cuda"] = r["cuda"].cpu()
        rng_json.append({"python": r["python"], "numpy": r["numpy"]})
    meta = {OPTIM_FORMAT_KEY: OPTIM_FORMAT, "param_groups": json.dumps(sd["param_groups"]),
            "scalars": json.dumps(scalars),
            STATE_KEY: json.dumps({"step": state.step, "rng": rng_json if state.rng is not None else None,
                                   "extra": state.extra})}
    save_file(tensors, os.fspath(path), metadata=meta)


def load_training_state(path: str | os.PathLike, opt: torch.optim.Optimizer) -> TrainingState | None:
    """Load the optimizer state of :func:`save_training_state` into ``opt``; the rest (None: an older file).
    ``opt``'s hyperparameters as the caller built it (lr, weight decay, ...) are kept: torch would take
    the saved ones, so a resume with another ``--lr`` trained on at the old one."""
    with safe_open(os.fspath(path), framework="pt") as f:
        meta = f.metadata() or {}
        if meta.get(OPTIM_FORMAT_KEY) != OPTIM_FORMAT:
            raise JNDPatchError(f"{path} is not a jnd-patch optimizer state (saved by save_training_state)")
        state: dict[int, dict] = {}
        rng_tensors: dict[str, torch.Tensor] = {}
        for key in f.keys():
            if key.startswith("rng."):
                rng_tensors[key] = f.get_tensor(key)
            else:
                pid, name = key.split(".", 1)
                state.setdefault(int(pid), {})[name] = f.get_tensor(key)
    for key, v in json.loads(meta["scalars"]).items():
        pid, name = key.split(".", 1)
        state.setdefault(int(pid), {})[name] = v
    wanted = [{k: v for k, v in g.items() if k != "params"} for g in opt.param_groups]
    opt.load_state_dict({"state": state, "param_groups": json.loads(meta["param_groups"])})
    for group, hyper in zip(opt.param_groups, wanted, strict=True):
        group.update(hyper)
    if STATE_KEY not in meta:
        return None
    saved = json.loads(meta[STATE_KEY])
    rng = None
    if saved["rng"] is not None:
        rng = [{**r, "torch": rng_tensors[f"rng.{i}.torch"], "cuda": rng_tensors.get(f"rng.{i}.cuda")}
               for i, r in enumerate(saved["rng"])]
    return TrainingState(step=int(saved["step"]), rng=rng, extra=saved["extra"])


# ---- all-or-nothing checkpoint files -----------------------------------------------------
def staged(path: Path) -> Path:
    """Where a file (or directory) is written before :func:`commit` moves it to ``path``."""
    return path.with_name(path.name + ".tmp")


def journal_of(path: Path) -> Path:
    """The journal of the checkpoint at ``path`` (it exists only while a commit is under way)."""
    return path.with_name(path.name + ".commit")


def _fsync(path: Path) -> None:
    if path.is_dir() and os.name != "posix":  # a directory's entries are durable on their own there
        return
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _pause(point: str) -> None:
    if os.environ.get(PAUSE_ENV) == f"{point}:{_commits[0]}":
        print(f"jnd-patch: paused at {point} of commit {_commits[0]}", file=sys.stderr, flush=True)
        time.sleep(600)


def commit(moves: Mapping[Path, Path], journal: Path) -> None:
    """Replace every target (key) by its staged file (value): all of them, or none if killed before the journal."""
    _commits[0] += 1
    for src in moves.values():
        _fsync(src)
    for d in {src.parent for src in moves.values()}:
        _fsync(d)
    _pause("staged")
    here = journal.parent
    record = [[os.path.relpath(src, here), os.path.relpath(dst, here)] for dst, src in moves.items()]
    tmp = staged(journal)
    tmp.write_text(json.dumps(record))
    _fsync(tmp)
    os.replace(tmp, journal)  # the commit point
    _fsync(journal.parent)
    _finish(journal, record, pause=True)


def _finish(journal: Path, record: list[list[str]], pause: bool = False) -> None:
    for i, (src, dst) in enumerate(record):
        s, d = journal.parent / src, journal.parent / dst
        if s.exists():  # gone: this move was done before the kill
            d.parent.mkdir(parents=True, exist_ok=True)
            os.replace(s, d)
        if pause and i == 0:
            _pause("replacing")
    for d in {(journal.parent / dst).parent for _, dst in record}:
        _fsync(d)
    journal.unlink()
    _fsync(journal.parent)


def recover(journal: Path, leftovers: Iterable[Path] = ()) -> None:
    """Finish the commit a kill interrupted (its journal exists), then delete staged ``leftovers`` of one that
    never reached its journal. Call on the main process before reading the checkpoint."""
    if journal.exists():
        _finish(journal, json.loads(journal.read_text()))
    staged(journal).unlink(missing_ok=True)
    for p in leftovers:
        if p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink(missing_ok=True)


# ---- what a checkpoint was trained on ----------------------------------------------------
def digest(*parts: bytes | str) -> str:
    """A short sha256 of ``parts`` (12 hex digits: enough to tell runs apart in an error message)."""
    h = hashlib.sha256()
    for p in parts:
        h.update(p.encode() if isinstance(p, str) else p)
    return h.hexdigest()[:12]


def weights_digest(model: nn.Module, per_tensor: int = 64) -> str:
    """Names, shapes and a strided sample of every tensor; bf16-rounded, so an fp32 and a bf16 copy agree."""
    parts: list[bytes | str] = []
    for name, t in model.state_dict().items():
        flat = t.detach().reshape(-1)
        sample = flat[:: max(1, flat.numel() // per_tensor)][:per_tensor]
        parts += [f"{name}{tuple(t.shape)}", sample.to("cpu", torch.bfloat16).float().numpy().tobytes()]
    return digest(*parts)


def check_resume(saved: Mapping[str, str], now: Mapping[str, str], where: str | os.PathLike) -> None:
    """Refuse to continue a checkpoint whose recorded identity (data, layout, model, run) differs from this run's.

    Both map an aspect to a description that names it (``"3 demos, 36 frames (sha ...)"``); aspects the
    checkpoint did not record are not compared.
    """
    diffs = [f"{k}: trained on {saved[k]}, this run has {v}" for k, v in now.items() if k in saved and saved[k] != v]
    if diffs:
        raise JNDPatchError(f"--resume: the checkpoint in {os.fspath(where)} does not match this run: "
                            + "; ".join(diffs) + ". Resume with what it was trained with, or write a new --out")


__all__ = ["PAUSE_ENV", "TrainingState", "check_resume", "commit", "digest", "gather_rng", "journal_of",
           "load_training_state", "make_accelerator", "recover", "rng_state", "save_training_state",
           "seed_everything", "set_rng_state", "staged", "warmup_cosine", "weights_digest"]

