"""Per-episode JSONL records: one line per finished episode, flushed at once, read back to resume.

Each process appends to its own file (``episodes.jsonl``, or ``episodes.shard{i}of{n}.jsonl``
when sharded), so shards never write the same file. A record's ``key`` names its episode
(model, suite, task, trial, setting, seed, step limit); a later record of the same key
supersedes an earlier one (``--retry-errors`` reruns failed-with-error episodes).
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path
from typing import Any

from ..errors import JNDPatchError

EPISODE_GLOB = "episodes*.jsonl"


def parse_shard(text: str | None, env: dict[str, str] | None = None) -> tuple[int, int]:
    """``"i/n"`` -> ``(i, n)``; without it, ``accelerate launch``'s ``RANK`` / ``WORLD_SIZE``, else (0, 1)."""
    if text is None:
        env = os.environ if env is None else env
        world = int(env.get("WORLD_SIZE", "1"))
        return (int(env.get("RANK", "0")), world) if world > 1 else (0, 1)
    try:
        i, n = (int(p) for p in text.split("/"))
    except ValueError:
        raise JNDPatchError(f"--shard must be 'i/n' (e.g. 0/4), got {text!r}") from None
    if not (n >= 1 and 0 <= i < n):
        raise JNDPatchError(f"--shard {text!r}: need 0 <= i < n")
    return i, n


def owns(index: int, shard: tuple[int, int]) -> bool:
    """Round-robin assignment of the ``index``-th (suite, task, trial) pair to a shard."""
    return index % shard[1] == shard[0]


def shard_file(out_dir: Path, shard: tuple[int, int]) -> Path:
    i, n = shard
    return out_dir / ("episodes.jsonl" if n == 1 else f"episodes.shard{i}of{n}.jsonl")


def episode_key(*, model: str, suite: str, task_id: int, trial: int, policy: str, ratio: float, ranker: str,
                seed: int, max_steps: int | None) -> str:
    return f"{model}|{suite}|{task_id}|{trial}|{policy}|{ratio:g}|{ranker}|{seed}|{max_steps or 'full'}"


def append_record(path: Path, record: dict[str, Any]) -> None:
    """Append one line and make it durable before the next episode starts."""
    path.parent.mkdir(parents=True, exist_ok=True)
    line = json.dumps(record, sort_keys=True, allow_nan=True)
    with open(path, "a", encoding="utf-8") as f:
        f.write(line + "\n")
        f.flush()
        os.fsync(f.fileno())


def read_records(out_dir: Path) -> list[dict[str, Any]]:
    """All records of all shards in ``out_dir``, the last one per key; a torn last line is skipped."""
    latest: dict[str, dict[str, Any]] = {}
    for path in sorted(Path(out_dir).glob(EPISODE_GLOB)):
        with open(path, encoding="utf-8") as f:
            for n, line in enumerate(f, 1):
                if not line.strip():
                    continue
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    warnings.warn(f"{path}:{n}: unreadable line skipped (a run stopped mid-write?)", stacklevel=2)
                    continue
                latest[rec["key"]] = rec
    return list(latest.values())
