"""Where a LIBERO episode's wall time goes, with the camera renders cut to the query steps and without.

Runs ``jnd_patch.libero.run_episode`` of one policy on one task, each benchmark initial state
twice, paired: ``render="every"`` (robosuite renders both cameras every control step) and
``render="query"`` (only the steps whose observation the policy reads). The order alternates by
trial. Times are accumulated by wrapping the functions an episode calls, which changes nothing it
computes: ``task.reset``, ``env.step`` (physics = its time less the renders inside it), each
camera observable's sensor, ``protocol.preprocess_image``, ``policy.predict`` and the
``on_query`` callback (it keeps the query images, as estimator-data collection does). Both modes
must send the same actions, see the same query images and end with the same success and steps.

    python benchmarks/bench_episode.py --trials 0 1 --markdown

prints the table; ``--markdown [PATH]`` also writes it as a results page (default
``docs/results/episode-cost.md``). Exit status 1 if the two modes differ.
"""

from __future__ import annotations

import argparse
import os
import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from jnd_patch.families import load_policy
from jnd_patch.libero import load_tasks, protocol
from jnd_patch.libero.episode import Observation, run_episode
from jnd_patch.libero.render import RENDER_MODES, camera_observables
from jnd_patch.pages import RESULTS_DIR, write_page

REPO = Path(__file__).resolve().parents[1]
CAMERA_ROWS = {protocol.PRIMARY_CAMERA: "render agentview", protocol.WRIST_CAMERA: "render wrist"}
ROWS = ["reset", "physics", *CAMERA_ROWS.values(), "preprocess", "policy", "recording", "other"]


class Clock:
    """Seconds and calls accumulated per component, by wrapping the functions that cost them."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)

    def wrap(self, name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds[name] += time.perf_counter() - t0
                self.calls[name] += 1

        if hasattr(fn, "__modality__"):  # a robosuite sensor: its observable reads this
            timed.__modality__ = fn.__modality__
        return timed


def episode(policy: Any, task: Any, trial: int, render: str, max_steps: int | None) -> dict[str, Any]:
    """One instrumented episode: seconds per component, renders per camera, actions, query images, outcome."""
    clock, actions, images = Clock(), [], []
    env = task.env()
    step = clock.wrap("step", env.step)

    def recorded_step(action: list[float]) -> tuple:
        actions.append(np.array(action))
        return step(action)

    reset = clock.wrap("reset", task.reset)

    def instrumented_reset(trial: int) -> dict:
        obs = reset(trial)  # a hard reset gives the cameras fresh sensors: wrap them after it
        for name, observable in camera_observables(env).items():
            observable._sensor = clock.wrap(CAMERA_ROWS.get(name, f"render {name}"), observable._sensor)
        return obs

    def on_query(ob: Observation) -> None:
        images.append(np.stack(ob.images))

    preprocess, predict = protocol.preprocess_image, policy.predict
    env.step, task.reset = recorded_step, instrumented_reset
    protocol.preprocess_image = clock.wrap("preprocess", preprocess)
    policy.predict = clock.wrap("policy", predict)
    protocol.set_seed(protocol.EVAL_SEED)
    t0 = time.perf_counter()
    try:
        result = run_episode(policy, task, trial, max_steps=max_steps, render=render,
                             on_query=clock.wrap("recording", on_query))
    finally:
        wall = time.perf_counter() - t0
        del env.step, task.reset, policy.predict
        protocol.preprocess_image = preprocess
    s = clock.seconds
    rendered = sum(s[row] for row in CAMERA_ROWS.values())
    seconds = {"reset": s["reset"], "physics": s["step"] - rendered, **{r: s[r] for r in CAMERA_ROWS.values()},
               "preprocess": s["preprocess"], "policy": s["policy"], "recording": s["recording"]}
    seconds["other"] = wall - sum(seconds.values())
    return {"trial": trial, "render": render, "wall": wall, "seconds": seconds, "success": result.success,
            "steps": result.steps, "queries": len(result.queries), "actions": np.stack(actions),
            "images": images, "renders": {r: clock.calls[r] for r in CAMERA_ROWS.values()}}


def identical(a: dict[str, Any], b: dict[str, Any]) -> dict[str, bool]:
    """Which of an episode pair's outcomes are bit-identical."""
    return {"actions": np.array_equal(a["actions"], b["actions"]),
            "query images": len(a["images"]) == len(b["images"])
            and all(np.array_equal(x, y) for x, y in zip(a["images"], b["images"], strict=True)),
            "success": a["success"] == b["success"], "steps": a["steps"] == b["steps"]}


def table(runs: list[dict[str, Any]], create_s: float) -> tuple[str, bool]:
    """The markdown of the measurements, and whether every pair was identical."""
    by = {m: [r for r in runs if r["render"] == m] for m in RENDER_MODES}
    mean = {m: {row: float(np.mean([r["seconds"][row] for r in rs])) for row in ROWS} for m, rs in by.items()}
    wall = {m: float(np.mean([r["wall"] for r in rs])) for m, rs in by.items()}
    per_hour = {m: 3600.0 / wall[m] for m in RENDER_MODES}
    lines = ["| component (s per episode) | every step: s | share | query steps only: s | share |",
             "|---|---:|---:|---:|---:|"]
    for row in ROWS:
        cells = " | ".join(f"{mean[m][row]:.2f} | {100 * mean[m][row] / wall[m]:.1f} %" for m in ("every", "query"))
        lines.append(f"| {row} | {cells} |")
    lines.append(f"| **episode** | **{wall['every']:.2f}** | 100 % | **{wall['query']:.2f}** | 100 % |")
    renders = {m: {row: float(np.mean([r["renders"][row] for r in rs])) for row in CAMERA_ROWS.values()}
               for m, rs in by.items()}
    for row in CAMERA_ROWS.values():
        ms = {m: 1000 * mean[m][row] / renders[m][row] if renders[m][row] else float("nan") for m in RENDER_MODES}
        lines.append(f"| {row}: renders per episode (ms each) | {renders['every'][row]:.0f} ({ms['every']:.0f} ms) "
                     f"| | {renders['query'][row]:.0f} ({ms['query']:.0f} ms) | |")
    lines += ["", f"- Episodes per hour per process: {per_hour['every']:.0f} (every step) -> "
              f"{per_hour['query']:.0f} (query steps only), **{wall['every'] / wall['query']:.2f}x**.",
              f"- Environment creation and first reset, once per task (not in the episodes above): {create_s:.1f} s "
              f"({create_s / protocol.TRIALS_PER_TASK:.2f} s an episode over the protocol's "
              f"{protocol.TRIALS_PER_TASK} trials).", "",
              "| trial | render | steps | queries | success | wall s |", "|---:|---|---:|---:|---|---:|"]
    lines += [f"| {r['trial']} | {r['render']} | {r['steps']} | {r['queries']} | {r['success']} | {r['wall']:.1f} |"
              for r in runs]
    same = True
    lines.append("")
    for trial in dict.fromkeys(r["trial"] for r in runs):
        pair = [r for r in runs if r["trial"] == trial]
        check = identical(*pair)
        same &= all(check.values())
        verdict = ", ".join(f"{k} {'identical' if v else 'DIFFERENT'}" for k, v in check.items())
        lines.append(f"- Trial {trial}, every step vs query steps only: {verdict} ({len(pair[0]['actions'])} actions, "
                     f"{len(pair[0]['images'])} queries).")
    return "\n".join(lines), same


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--policy", default=str(REPO / "checkpoints" / "bc-oft-object"), help="checkpoint to roll out")
    p.add_argument("--suite", default="libero_object")
    p.add_argument("--task-id", type=int, default=0)
    p.add_argument("--trials", type=int, nargs="+", default=[0, 1], help="benchmark initial states")
    p.add_argument("--max-steps", type=int, default=None, help="policy steps per episode (default: the suite's)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (the renderer shares the cores)")
    p.add_argument("--markdown", type=Path, nargs="?", const=RESULTS_DIR / "episode-cost.md", default=None,
                   metavar="PATH", help="also write the page (default path: docs/results/episode-cost.md)")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    load_start = os.getloadavg()[0]
    policy = load_policy(args.policy)
    (task,) = load_tasks(args.suite, [args.task_id])
    blank = np.full((protocol.MODEL_RESOLUTION, protocol.MODEL_RESOLUTION, 3), 127, np.uint8)
    policy.predict([blank] * policy.views, task.instruction, np.zeros(8) if policy.uses_proprio else None)  # warm up
    t0 = time.perf_counter()
    task.reset(args.trials[0])
    create_s = time.perf_counter() - t0
    runs = []
    try:
        for i, trial in enumerate(args.trials):
            for render in RENDER_MODES if i % 2 == 0 else RENDER_MODES[::-1]:
                runs.append(episode(policy, task, trial, render, args.max_steps))
                r = runs[-1]
                print(f"trial {trial} render={render}: {r['steps']} steps, success {r['success']}, {r['wall']:.1f} s",
                      flush=True)
    finally:
        task.close()
    body, same = table(runs, create_s)
    load = (f"- Load average (1 min) at start / end: {load_start:.1f} / {os.getloadavg()[0]:.1f} on "
            f"{os.cpu_count()} cores; torch threads {args.threads}.")
    body = (f"{Path(args.policy).name} on {args.suite} task {args.task_id} ({task.instruction!r}), benchmark "
            f"initial states {args.trials}, up to {args.max_steps or task.max_steps} policy steps after "
            f"{protocol.WAIT_STEPS} wait steps; every share is of the episode's wall time.\n\n{body}\n{load}\n")
    print(body)
    if args.markdown is not None:
        title = "What a LIBERO episode costs, with and without the render cut"
        print(f"page -> {write_page(args.markdown, title, body)}")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
