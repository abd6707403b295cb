"""Which demonstrations a trained policy saw: its split, mapped from cache episode ids back to files.

A ``python -m jnd_patch.training.policy_train`` checkpoint names its held-out demonstrations by
the episode ids of its BC cache, whose order is ``usable_demos``' (files sorted by name, the
usable demos of each in order). The benchmarks replay the held-out ones, estimator data and
validation rollouts start from the training or held-out ones, and the benchmark's fixed initial
states stay unseen by all of them.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

from ..errors import DemoFileError, JNDPatchError
from . import hdf5
from .env import LiberoTask, with_demo_states


def demo_files(demos: str | os.PathLike) -> list[Path]:
    path = Path(demos)
    files = sorted(path.glob("*.hdf5")) if path.is_dir() else [path]
    if not files or not all(f.exists() for f in files):
        raise DemoFileError(f"no LIBERO demonstration files (*.hdf5) at {path}")
    return files


def usable_demos(files: list[Path], views: int) -> tuple[list[tuple[Path, str, int, str]], hdf5.DemoReport]:
    """(file, demo name, length, instruction) of every usable demonstration, in a fixed order (the BC cache's
    episode order), and the report."""
    scans = [hdf5.scan_file(p, views=views, actions=True, proprio=True) for p in files]
    hdf5.check_tasks(scans)
    return [(s.path, n, t, s.instruction) for s in scans for n, t in s.kept.items()], hdf5.DemoReport(scans)


def episode_sources(demos: str | os.PathLike, views: int = 2) -> list[tuple[Path, int]]:
    """(file, demo index ``i`` of ``demo_i``) of every episode a cache of ``demos`` holds, in its episode order.

    A policy's provenance names its held-out demonstrations by these episode ids; this maps them
    back to the files (the same scan and order as ``build_cache``).
    """
    rows, _ = usable_demos(demo_files(demos), views)
    return [(p, int(name.removeprefix("demo_"))) for p, name, _, _ in rows]


def policy_split(policy_dir: str | os.PathLike, demos: str | os.PathLike) -> dict[str, list[tuple[Path, int]]]:
    """The demonstrations a ``policy_train`` checkpoint trained on and held out, as (file, demo index).

    ``"train"`` in the cache's order, ``"heldout"`` in the provenance's; ``demos`` must be the
    checkpoint's own (the same files and count), else DemoFileError names the difference.
    """
    config = Path(policy_dir) / "config.json"
    data = json.loads(config.read_text()).get("provenance", {}).get("data", {}) if config.exists() else {}
    if "heldout_episodes" not in data:
        raise DemoFileError(f"{policy_dir} names no training split (provenance.data.heldout_episodes): "
                            "not a python -m jnd_patch.training.policy_train checkpoint")
    sources = episode_sources(demos)
    names = sorted({p.name for p, _ in sources})
    if len(sources) != data.get("demos") or names != sorted(data.get("files", names)):
        raise DemoFileError(f"{demos} holds {len(sources)} demos in {len(names)} file(s), but {policy_dir} trained "
                            f"on {data.get('demos')} in {len(data.get('files', []))}: pass the policy's own demos")
    held = [int(e) for e in data["heldout_episodes"]]
    kept_out = set(held)
    return {"train": [s for e, s in enumerate(sources) if e not in kept_out], "heldout": [sources[e] for e in held]}


def by_file(sources: list[tuple[Path, int]]) -> dict[str, list[int]]:
    """(file, demo index) pairs -> file name -> demo indices, in order (``convert_libero_hdf5``'s ``demos``)."""
    out: dict[str, list[int]] = {}
    for path, demo in sources:
        out.setdefault(Path(path).name, []).append(demo)
    return out


INIT_STATES = ("benchmark", "train-demos:DIR", "heldout-demos:DIR")


def parse_init_states(text: str) -> tuple[str, str | None]:
    """``--init-states``: ``benchmark`` -> ("benchmark", None); ``train-demos:DIR`` / ``heldout-demos:DIR`` ->
    (split, DIR), the initial states of the demonstrations in DIR the policy trained on / held out."""
    kind, _, demos = text.partition(":")
    if text == "benchmark" or (kind in ("train-demos", "heldout-demos") and demos):
        return kind, demos or None
    raise JNDPatchError(f"--init-states {text!r}: use one of {', '.join(INIT_STATES)} (DIR: the directory of "
                        "demonstrations the policy was trained on)")


def with_init_states(tasks: Sequence[LiberoTask], init_states: str, policy_dir: str | os.PathLike,
                     trials: int) -> list[LiberoTask]:
    """``tasks`` as ``--init-states`` asks: unchanged for ``benchmark``, else ``demo_state_tasks``."""
    kind, demos = parse_init_states(init_states)
    if kind == "benchmark":
        return list(tasks)
    return demo_state_tasks(tasks, policy_dir, demos, heldout=kind == "heldout-demos", trials=trials)


def demo_state_tasks(tasks: Sequence[LiberoTask], policy_dir: str | os.PathLike, demos: str | os.PathLike, *,
                     heldout: bool, trials: int) -> list[LiberoTask]:
    """``tasks`` started from the first ``trials`` initial states of the policy's training (or held-out)
    demonstrations of each task: fresh placements, never the benchmark's fixed states."""
    picked = by_file(policy_split(policy_dir, demos)["heldout" if heldout else "train"])
    split = "held-out" if heldout else "training"
    out = []
    for task in tasks:
        name = f"{task.name}{hdf5.FILE_SUFFIX}"
        have = len(picked.get(name, []))
        if have < trials:
            fewest = min(len(picked.get(f"{t.name}{hdf5.FILE_SUFFIX}", [])) for t in tasks)
            raise JNDPatchError(f"{demos} has {have} {split} demonstrations of {task.suite} task {task.task_id} "
                                f"({name}), fewer than --trials {trials}: pass --trials {fewest} or less")
        out.append(with_demo_states(task, Path(demos) / name, picked[name][:trials]))
    return out


__all__ = ["INIT_STATES", "by_file", "demo_files", "demo_state_tasks", "episode_sources", "parse_init_states",
           "policy_split", "usable_demos", "with_init_states"]
