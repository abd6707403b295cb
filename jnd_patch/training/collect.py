"""Roll out a policy in LIBERO and store what it saw as observation shards: ``python -m jnd_patch.training.collect``.

Each model query of ``jnd_patch.libero.run_episode`` (the public evaluation loop: seeds,
wait steps, image preprocessing, action chunking) is written as one observation: the frames
exactly as the model saw them, the instruction and, for policies that read it, the raw
proprio state. Estimators are trained on the vanilla policy's own observations (no patch).
``--init-states train-demos:DIR`` starts the episodes from the initial states of the
demonstrations a ``policy_train`` checkpoint trained on (``jnd_patch.libero.splits``), so the
estimator's data leaves the benchmark's fixed states and the policy's held-out demonstrations unseen.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from ..errors import JNDPatchError
from .data import ShardWriter


def collect(policy, tasks: Sequence, trials: Sequence[int], out_dir: str | os.PathLike, *,
            max_steps: int | None = None, every: int = 1, shard_size: int = 256, progress: bool = True,
            init_states: str = "benchmark") -> dict:
    """Roll out ``policy`` on every (task, trial); write every ``every``-th query. Returns a summary."""
    from tqdm.auto import tqdm

    from ..libero import run_episode

    if every < 1:
        raise JNDPatchError(f"every must be >= 1, got {every}")
    desc = {"source": "libero-rollout", "model": policy.name, "suites": sorted({t.suite for t in tasks}),
            "tasks": [t.task_id for t in tasks], "trials": list(trials), "init_states": init_states,
            "max_steps": max_steps, "every": every}
    summary = {"episodes": 0, "successes": 0, "observations": 0, "seconds": 0.0}
    t0 = time.perf_counter()
    bar = tqdm(total=len(tasks) * len(trials), unit="episode", disable=not progress, desc="collect")
    with ShardWriter(out_dir, shard_size=shard_size, description=desc) as writer:
        for task in tasks:
            try:
                for trial in trials:
                    episode = summary["episodes"]
                    queries = [0]

                    def on_query(ob, episode=episode, queries=queries) -> None:
                        if queries[0] % every == 0:
                            writer.add(np.stack(ob.images), ob.instruction, ob.proprio, episode=episode,
                                       step=ob.step)
                            summary["observations"] += 1
                        queries[0] += 1

                    result = run_episode(policy, task, trial, max_steps=max_steps, on_query=on_query)
                    summary["episodes"] += 1
                    summary["successes"] += int(result.success)
                    bar.update(1)
                    bar.set_postfix(observations=summary["observations"])
            finally:
                task.close()
    bar.close()
    summary["seconds"] = time.perf_counter() - t0
    summary["shards"] = [os.fspath(p) for p in writer.paths]
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    from ..families.loading import load_policy
    from ..libero import load_tasks
    from ..libero.splits import parse_init_states, with_init_states

    p = argparse.ArgumentParser(prog="python -m jnd_patch.training.collect", description=__doc__.split("\n")[0])
    p.add_argument("--model", required=True, help="tiny, tiny-oft, or a hub id / local checkpoint")
    p.add_argument("--suite", required=True, help="libero_spatial, libero_object, libero_goal or libero_10")
    p.add_argument("--task-ids", type=int, nargs="+", default=None, help="task ids (default: all)")
    p.add_argument("--trials", type=int, default=1, help="initial states 0..n-1 per task")
    p.add_argument("--init-states", default="benchmark", help="benchmark (the suite's fixed initial states) | "
                   "train-demos:DIR | heldout-demos:DIR (those of the demonstrations in DIR that the policy, a "
                   "policy_train checkpoint, trained on / held out)")
    p.add_argument("--max-steps", type=int, default=None, help="policy steps per episode (default: the suite's)")
    p.add_argument("--every", type=int, default=1, help="keep every k-th model query")
    p.add_argument("--out", required=True, help="empty directory for the shards")
    p.add_argument("--shard-size", type=int, default=256)
    p.add_argument("--device", default="cpu")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    parse_init_states(args.init_states)  # refused before the policy loads
    if args.trials < 1:
        raise JNDPatchError("--trials must be >= 1")
    if torch.device(args.device).type == "cpu":
        torch.set_num_threads(1)  # the simulator renders on the same cores (see jnd_patch.libero.run)
    policy = load_policy(args.model, device=args.device, suite=args.suite)
    tasks = load_tasks(args.suite, args.task_ids)
    tasks = with_init_states(tasks, args.init_states, args.model, args.trials)
    summary = collect(policy, tasks, list(range(args.trials)), args.out, max_steps=args.max_steps, every=args.every,
                      shard_size=args.shard_size, progress=not args.no_progress, init_states=args.init_states)
    print(f"{summary['observations']} observations from {summary['episodes']} episodes "
          f"({summary['successes']} successful) in {summary['seconds']:.0f} s -> {Path(args.out)}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())


__all__ = ["collect", "main"]
