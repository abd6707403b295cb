"""A policy's own demonstrations as estimator data: ``python -m jnd_patch.training.demo_shards``.

The estimator of a ``policy_train`` checkpoint trains on the expert frames the policy trained on,
never on the demonstrations it held out (the benchmarks' test set). The last
``--validation-per-task`` training demonstrations of each task file are set apart as the
validation set that picks the estimator's settings (``benchmarks/bench_jnd.py --demo-ids``): the
last, because rollouts and takeovers from ``--init-states train-demos`` start from the first ones,
and a validation demonstration must not be a rollout's start.

    python -m jnd_patch.training.demo_shards --policy checkpoints/NAME --demos DEMOS --views 2 \
        --every 2 --out data/NAME-demos

writes ``OUT/train`` and ``OUT/validation`` (observation shards, ``jnd_patch.training.data``) and
``OUT/split.json`` (file -> demo indices of each part).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

from ..errors import JNDPatchError
from ..libero.splits import by_file, demo_files, policy_split
from .data import convert_libero_hdf5


def estimator_split(policy_dir: str | Path, demos: str | Path, validation_per_task: int) -> dict[str, dict]:
    """``{"train": file -> demos, "validation": file -> demos}``: the policy's training split, the last
    ``validation_per_task`` demos of each file set apart (rollouts from ``train-demos`` start from the
    first); its held-out demos in neither."""
    if validation_per_task < 0:
        raise JNDPatchError(f"--validation-per-task must be >= 0, got {validation_per_task}")
    train = by_file(policy_split(policy_dir, demos)["train"])
    short = sorted(name for name, ids in train.items() if len(ids) <= validation_per_task)
    if short:
        raise JNDPatchError(f"{short} keep no training demos after {validation_per_task} validation demo(s): "
                            "pass a smaller --validation-per-task")
    cut = {k: len(v) - validation_per_task for k, v in train.items()}
    return {"train": {k: v[:cut[k]] for k, v in train.items()}, "validation": {k: v[cut[k]:] for k, v in train.items()}}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m jnd_patch.training.demo_shards", description=__doc__.split("\n")[0])
    p.add_argument("--policy", required=True, help="a python -m jnd_patch.training.policy_train checkpoint")
    p.add_argument("--demos", required=True, help="the demonstration directory it was trained on")
    p.add_argument("--out", required=True, help="directory for train/, validation/ and split.json")
    p.add_argument("--views", type=int, choices=(1, 2), default=2, help="1: OpenVLA (primary), 2: OFT (+ wrist)")
    p.add_argument("--every", type=int, default=2, help="keep every k-th frame")
    p.add_argument("--validation-per-task", type=int, default=1)
    args = p.parse_args(argv)
    split = estimator_split(args.policy, args.demos, args.validation_per_task)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "split.json").write_text(json.dumps({"policy": Path(args.policy).name, **split}, indent=1))
    files = demo_files(args.demos)
    for part, demos in split.items():
        if any(demos.values()):
            shards = convert_libero_hdf5(files, out / part, views=args.views, every=args.every, demos=demos)
            print(f"{part}: {sum(map(len, demos.values()))} demos -> {len(shards)} shard(s) in {out / part}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())


__all__ = ["estimator_split", "main"]
