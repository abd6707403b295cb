"""Expert-takeover demonstrations, DAgger's relabelling: ``python -m jnd_patch.training.takeover``.

A behaviour-cloned policy fails in states its demonstrations never reach: a grasp missed by a
centimetre, an empty gripper carried to the basket. Here the policy drives an episode (the
public evaluation loop, :func:`jnd_patch.libero.run_episode`) for its first ``K`` control
steps; then the scripted expert takes over from the state the policy reached
(:meth:`PickPlaceExpert.take_over`, phase read from the state) and finishes the task, and the
expert's part is recorded as a demonstration in the demonstrations' HDF5 layout, starting at
the takeover state. ``K`` is drawn per episode, uniformly over whole action chunks up to
``--max-takeover``, so the data covers the policy's states early and late.

Episodes start from the initial states of the demonstrations the policy trained on (never the
benchmark's fixed states, never its held-out demonstrations). Each is a pure function of
(task, trial, draw): a rerun adds what the files lack. Train on them with
``policy_train --extra-demos OUT``: always training data, never held out.

    python -m jnd_patch.training.takeover --model checkpoints/NAME --demos DEMOS --trials 5 --draws 2 \\
        --out data/takeover --shard 0/2
"""

from __future__ import annotations

import argparse
import json
import time
import zlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from ..errors import JNDPatchError

TAKEOVER_NOISE = 0.1  # DART noise on the expert's executed arm actions, as the demonstrations


def takeover_step(task_id: int, trial: int, draw: int, chunk: int, max_takeover: int) -> int:
    """The control step at which the expert takes over: a seeded whole number of chunks in
    ``[chunk, max_takeover]`` (the policy queries once per chunk)."""
    chunks = max(1, max_takeover // chunk)
    rng = np.random.default_rng(zlib.crc32(f"takeover/{task_id}/{trial}/{draw}".encode()))
    return chunk * int(rng.integers(1, chunks + 1))


def record_takeover(policy, task, trial: int, draw: int, *, max_takeover: int, res: int) -> dict:
    """One episode: the policy for ``takeover_step(...)`` steps, then the expert to the end.

    Returns ``{"status": "policy_succeeded" | "expert_failed" | "recorded", "takeover", "data", "meta"}``.
    """
    from ..libero import protocol, run_episode
    from ..libero.demos import run_expert
    from ..libero.expert import PickPlaceExpert, measure

    k = takeover_step(task.task_id, trial, draw, policy.chunk, max_takeover)
    env = task.env()
    expert = PickPlaceExpert.for_env(env)
    rest: list[float] = []

    def on_query(ob) -> None:  # the first query follows the wait steps: the objects have settled
        if not rest:
            rest.append(measure(env.sim, expert.target).z_min)

    result = run_episode(policy, task, trial, max_steps=k, on_query=on_query)
    out = {"takeover": k, "data": None, "meta": {}}
    if result.success:
        return out | {"status": "policy_succeeded"}
    state = np.asarray(env.sim.get_state().flatten(), dtype=np.float64)
    obs = env.env._get_observations(force_update=True)  # the takeover state's frames, rendered now
    expert.take_over(env, rest[0])
    phase = expert.phase
    seed = zlib.crc32(f"takeover-noise/{task.task_id}/{trial}/{draw}".encode())
    data, done = run_expert(env, obs, expert, np.random.default_rng(seed), noise=TAKEOVER_NOISE,
                            max_steps=task.max_steps - k, frames=True)
    if not done:
        return out | {"status": "expert_failed"}
    data["init_state"] = state
    meta = {"policy": policy.name, "trial": trial, "draw": draw, "takeover_step": k, "takeover_phase": phase,
            "regrasps": expert.regrasps, "noise": TAKEOVER_NOISE, "res": res, "wait_steps": protocol.WAIT_STEPS}
    return out | {"status": "recorded", "data": data, "meta": meta}


def collect_takeovers(policy, tasks: Sequence, trials: int, draws: int, out: str | Path, *, max_takeover: int,
                      shard: tuple[int, int] = (0, 1), progress: bool = True) -> dict:
    """Record what the files lack for every (task, trial, draw) of this shard; a summary line is
    appended to ``OUT/takeover.jsonl``. Demo index ``trial * draws + draw``."""
    from tqdm.auto import tqdm

    from ..libero.demos import DemoSpec, demo_file, existing_demos, write_demo
    from ..libero.records import owns

    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    jobs = [(task, t, d) for task in tasks for t in range(trials) for d in range(draws)]
    jobs = [(task, t, d) for task, t, d in jobs if owns((task.task_id, t, d), shard)]
    summary = {"shard": "/".join(map(str, shard)), "episodes": 0, "recorded": 0, "policy_succeeded": 0,
               "expert_failed": 0, "skipped": 0, "steps": 0, "seconds": 0.0, "phases": {}}
    t0 = time.perf_counter()
    bar = tqdm(total=len(jobs), unit="episode", disable=not progress, desc="takeover")
    for task, trial, draw in jobs:
        i = trial * draws + draw
        path = demo_file(out_dir, task.name)
        if i in existing_demos(path):
            summary["skipped"] += 1
        else:
            r = record_takeover(policy, task, trial, draw, max_takeover=max_takeover, res=task.resolution)
            summary["episodes"] += 1
            summary[r["status"]] += 1
            if r["status"] == "recorded":
                spec = DemoSpec(task.suite, task.task_id, i, task.bddl_file, TAKEOVER_NOISE, task.resolution,
                                True, task.max_steps)
                write_demo(path, task, {"spec": spec, "data": r["data"], "meta": r["meta"]})
                summary["steps"] += len(r["data"]["actions"])
                phase = r["meta"]["takeover_phase"]
                summary["phases"][phase] = summary["phases"].get(phase, 0) + 1
        bar.update(1)
    bar.close()
    summary["seconds"] = time.perf_counter() - t0
    with open(out_dir / "takeover.jsonl", "a") as f:
        f.write(json.dumps(summary) + "\n")
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    from ..families.loading import load_policy
    from ..libero import load_tasks
    from ..libero.records import parse_shard
    from ..libero.splits import with_init_states

    p = argparse.ArgumentParser(prog="python -m jnd_patch.training.takeover", description=__doc__.split("\n")[0])
    p.add_argument("--model", required=True, help="a policy_train checkpoint (its training demos give the states)")
    p.add_argument("--demos", required=True, help="the demonstrations directory the policy trained on")
    p.add_argument("--suite", default="libero_object")
    p.add_argument("--task-ids", type=int, nargs="+", default=None, help="task ids (default: all)")
    p.add_argument("--trials", type=int, default=5, help="training-demo initial states per task")
    p.add_argument("--draws", type=int, default=1, help="takeover steps drawn per initial state")
    p.add_argument("--max-takeover", type=int, default=160, help="latest takeover control step")
    p.add_argument("--shard", default="0/1",
                   help="i/n: this process records the episodes whose task id + trial + draw is i mod n")
    p.add_argument("--out", required=True, help="directory for the <task>_demo.hdf5 files")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    shard = parse_shard(args.shard)
    if args.trials < 1 or args.draws < 1 or args.max_takeover < 1:
        raise JNDPatchError(f"--trials, --draws and --max-takeover must be >= 1; got {args.trials}, {args.draws}, "
                            f"{args.max_takeover}")
    torch.set_num_threads(1)  # the simulator renders on the same cores
    policy = load_policy(args.model, suite=args.suite)
    tasks = with_init_states(load_tasks(args.suite, args.task_ids), f"train-demos:{args.demos}", args.model,
                             args.trials)
    s = collect_takeovers(policy, tasks, args.trials, args.draws, args.out, max_takeover=args.max_takeover,
                          shard=shard, progress=not args.no_progress)
    print(json.dumps(s))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())


__all__ = ["collect_takeovers", "main", "record_takeover", "takeover_step"]
