"""Per-episode JSONL records: one line per finished episode, flushed at once, read back to resume.

Each process appends to its own file (``episodes.jsonl``, or ``episodes.shard{i}of{n}.jsonl``
when sharded), so shards never write the same file. A record's ``key`` names its episode:
model, suite, task, trial, setting, and the id of its ``fingerprint`` (everything else that
changes the numbers: estimator path and file hash, patch options, dtype, device type, step
limit, seed), so a rerun with other settings runs its own episodes instead of "resuming"
old ones. Of several records of one key the newest (``time_ns``) wins, whatever file it is
in (``--retry-errors`` and interrupted episodes rerun).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import time
import warnings
from pathlib import Path
from typing import Any

from ..errors import JNDPatchError

EPISODE_GLOB = "episodes*.jsonl"
_SHARD_FILE = re.compile(r"^episodes\.shard(\d+)of(\d+)\.jsonl$")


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


def owns(ids: tuple[int, ...], shard: tuple[int, int]) -> bool:
    """Whether ``shard`` runs the episode named by ``ids`` (task id, trial[, draw]): by the ids, not by a
    position in the run's list, so that more --trials or other --task-ids never move an episode to
    another shard (two shards started with different lists then still split the episodes); each task's
    trials alternate between shards, so a shard gets its share within one episode per task."""
    return sum(ids) % shard[1] == shard[0]


def shard_file(out_dir: Path, shard: tuple[int, int]) -> Path:
    i, n = shard
    return out_dir / ("episodes.jsonl" if n == 1 else f"episodes.shard{i}of{n}.jsonl")


def missing_shards(out_dir: Path) -> list[str]:
    """Shard files a sharded run should have written but that are absent from ``out_dir``."""
    present: dict[int, set[int]] = {}
    for path in Path(out_dir).glob(EPISODE_GLOB):
        m = _SHARD_FILE.match(path.name)
        if m:
            present.setdefault(int(m.group(2)), set()).add(int(m.group(1)))
    return [shard_file(Path(out_dir), (i, n)).name for n, seen in sorted(present.items()) for i in range(n)
            if i not in seen]


def file_digest(path: str | Path) -> str:
    """Short sha256 of a file's bytes (an estimator retrained in place gets a new fingerprint)."""
    try:
        with Path(path).expanduser().open("rb") as f:
            return hashlib.file_digest(f, "sha256").hexdigest()[:16]
    except OSError as exc:
        raise JNDPatchError(f"cannot read {path} ({exc}); pass an existing --estimator file or --model "
                            "checkpoint") from exc


SHARD_INDEX = "model.safetensors.index.json"


def weights_digest(model: str) -> str | None:
    """Short sha256 of a local checkpoint directory's weights, so that a policy retrained in place runs
    new episodes instead of resuming the old one's: ``model.safetensors``, or a sharded checkpoint's
    index with every shard it names (the index alone stays the same when the same architecture is
    retrained). None for a hub id or a stand-in (``tiny``): their names already say what runs."""
    path = Path(model).expanduser()
    if (path / "model.safetensors").is_file():
        return file_digest(path / "model.safetensors")
    if not (path / SHARD_INDEX).is_file():
        return None
    try:
        shards = sorted(set(json.loads((path / SHARD_INDEX).read_text())["weight_map"].values()))
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise JNDPatchError(f"{path / SHARD_INDEX}: not a safetensors shard index ({exc}); repair or remove "
                            "it") from exc
    parts = [file_digest(path / SHARD_INDEX), *(file_digest(path / name) for name in shards)]
    return hashlib.sha256(" ".join(parts).encode()).hexdigest()[:16]


def fingerprint_id(fingerprint: dict[str, Any]) -> str:
    """Short stable id of a fingerprint dict (key order does not matter)."""
    text = json.dumps(fingerprint, sort_keys=True, default=repr)
    return hashlib.sha256(text.encode()).hexdigest()[:10]


def episode_key(*, model: str, suite: str, task_id: int, trial: int, policy: str, ratio: float, ranker: str,
                fingerprint: dict[str, Any]) -> str:
    return f"{model}|{suite}|{task_id}|{trial}|{policy}|{ratio:g}|{ranker}|{fingerprint_id(fingerprint)}"


Episode = tuple[str, int, int]  # (suite, task_id, trial): what pairs rows in a closed-loop comparison


def episode(record: dict[str, Any]) -> Episode:
    return record["suite"], int(record["task_id"]), int(record["trial"])


def newest_per_episode(records: list[dict[str, Any]]) -> tuple[dict[Episode, dict[str, Any]], tuple[Episode, ...], int]:
    """One row's records, one per episode: ``(kept, duplicates, interrupted)``. Of several records of
    an episode (several keys: e.g. an estimator retrained in place) the newest is chosen first and left
    out if it was interrupted, so an older record never stands in for an interrupted rerun; ``kept`` is
    in episode order, ``interrupted`` counts the episodes left out."""
    newest: dict[Episode, dict[str, Any]] = {}
    dups: set[Episode] = set()
    for r in records:
        ep = episode(r)
        old = newest.get(ep)
        if old is not None:
            dups.add(ep)
            if r.get("time_ns", 0) < old.get("time_ns", 0):
                continue
        newest[ep] = r
    kept = {ep: r for ep, r in sorted(newest.items()) if not r.get("interrupted")}
    return kept, tuple(sorted(dups)), len(newest) - len(kept)


def append_record(path: Path, record: dict[str, Any]) -> None:
    """Append one line (stamped with ``time_ns`` unless it has one) and make it durable before the
    next episode starts.

    A file that does not end in a newline (a run killed mid-write) first gets one, so the torn
    bytes stay a line of their own and this record is readable.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    record = {"time_ns": time.time_ns(), **record}
    line = json.dumps(record, sort_keys=True, allow_nan=True).encode("utf-8")
    with open(path, "ab+") as f:
        if f.tell():
            f.seek(-1, os.SEEK_END)
            if f.read(1) != b"\n":
                line = b"\n" + line
        f.write(line + b"\n")
        f.flush()
        os.fsync(f.fileno())


def read_records(out_dir: Path) -> list[dict[str, Any]]:
    """All records of all shards in ``out_dir``, the newest (``time_ns``) per key; a torn line is skipped.

    Every complete record is recovered, also one written straight after torn bytes on the same
    line (files of older versions). Records without ``time_ns`` (older files) count as older
    than any stamped one; among equals the later line wins.
    """
    latest: dict[str, dict[str, Any]] = {}
    for path in sorted(Path(out_dir).glob(EPISODE_GLOB)):
        with open(path, encoding="utf-8", errors="replace") as f:
            for n, line in enumerate(f, 1):
                if not line.strip():
                    continue
                rec, torn = _parse_line(line)
                if rec is None:
                    warnings.warn(f"{path}:{n}: unreadable line skipped (a run stopped mid-write?)", stacklevel=2)
                    continue
                if torn:
                    warnings.warn(f"{path}:{n}: torn bytes before a complete record skipped (a run stopped "
                                  "mid-write)", stacklevel=2)
                old = latest.get(rec["key"])
                if old is None or rec.get("time_ns", 0) >= old.get("time_ns", 0):
                    latest[rec["key"]] = rec
    return list(latest.values())


def _whole(line: str) -> dict[str, Any] | None:
    """The record that is the whole line, or None."""
    try:
        rec = json.loads(line)
    except json.JSONDecodeError:
        return None
    return rec if isinstance(rec, dict) and isinstance(rec.get("key"), str) else None


def _parse_line(line: str) -> tuple[dict[str, Any] | None, bool]:
    """``(record, torn)``: the whole line, else the complete record ending it after torn bytes, else None."""
    rec = _whole(line)
    if rec is not None:
        return rec, False
    decoder = json.JSONDecoder()
    text = line.rstrip()
    start = text.find("{", 1)
    while start != -1:
        try:
            obj, end = decoder.raw_decode(text, start)
        except json.JSONDecodeError:
            obj, end = None, -1
        if end == len(text) and isinstance(obj, dict) and isinstance(obj.get("key"), str):
            return obj, True
        start = text.find("{", start + 1)
    return None, False
