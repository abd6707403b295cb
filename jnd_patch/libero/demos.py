"""Record scripted-expert demonstrations in LIBERO's HDF5 layout: ``python -m jnd_patch.libero.demos``.

One file per task, ``<task name>_demo.hdf5``, as LIBERO ships them: ``data`` (attributes
``problem_info``, ``env_args``, ``bddl_file_name``), and per demonstration ``data/demo_i`` with
``actions`` (T, 7; the expert's clean action), ``states`` (T, S; ``attrs["init_state"]`` is the
state the episode starts from), ``rewards``, ``dones``, ``robot_states`` and ``obs/``
(``agentview_rgb``, ``eye_in_hand_rgb``: raw renders as the simulator returns them, uint8;
``ee_states`` = eef position + axis-angle, ``ee_pos``, ``ee_ori``, ``gripper_states``,
``joint_states``); the layout's facts and checks are :mod:`jnd_patch.libero.hdf5`'s.
``jnd_patch.training.data.convert_libero_hdf5`` and LIBERO's own tools read them.

An episode follows the evaluation's loop: reset, ``set_init_state``, 10 no-op wait steps (not
recorded), then one recorded step per expert action until success. Initial states are fresh
draws of the task's placement distribution (``np.random.seed(seed)`` then ``env.reset()``), so
the benchmark's 50 fixed initial states stay unseen for evaluation. Executed actions get
DART-style Gaussian noise on the six arm dimensions while the clean action is recorded, so the
demonstrations visit states off the expert's path and show the way back. Every demonstration
is a pure function of (suite, task, index, attempt): a rerun skips what the file already holds
and adds what is missing. ``--frames none`` runs physics only (no renders) to measure the
expert's success rate and speed.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import time
import zlib
from collections.abc import Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import JNDPatchError
from . import hdf5, protocol

MAX_ATTEMPTS = 5  # fresh initial states tried per demonstration index before giving up
LOCK_WAIT_S = 300.0  # how long a writer waits for another shard's hold on a task file
ORDER_BLOCK = 25  # demonstration indices per task before the next task's turn (few environment switches)


@dataclass(frozen=True)
class DemoSpec:
    """What one worker needs to record one demonstration (picklable)."""

    suite: str
    task_id: int
    index: int
    bddl_file: str
    noise: float
    res: int
    frames: bool
    max_steps: int

    def seed(self, attempt: int) -> int:
        return zlib.crc32(f"{self.suite}/{self.task_id}/{self.index}/{attempt}".encode())


_ENVS: dict[tuple[str, int, bool], object] = {}


def _env(spec: DemoSpec):
    """The environment of (task, resolution, frames) in this worker process; the previous one is closed."""
    key = (spec.bddl_file, spec.res, spec.frames)
    if key not in _ENVS:
        from .env import import_libero

        for other in list(_ENVS):  # one environment per worker: each holds ~1 GB of simulator and renderer
            _ENVS.pop(other).close()

        _, _, render_env = import_libero()
        env = render_env(bddl_file_name=spec.bddl_file, camera_heights=spec.res, camera_widths=spec.res,
                         use_camera_obs=spec.frames)
        env.seed(protocol.ENV_SEED)
        _ENVS[key] = env
    return _ENVS[key]


def _obs_row(obs: dict) -> dict[str, np.ndarray]:
    pos = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
    ori = protocol.quat_to_axis_angle(obs["robot0_eef_quat"])
    return {"ee_pos": pos, "ee_ori": ori, hdf5.EE_STATES: np.concatenate([pos, ori]),
            "gripper_states": np.asarray(obs["robot0_gripper_qpos"], dtype=np.float64),
            "joint_states": np.asarray(obs["robot0_joint_pos"], dtype=np.float64)}


def run_expert(env, obs: dict, expert, rng: np.random.Generator, *, noise: float, max_steps: int,
               frames: bool) -> tuple[dict[str, np.ndarray | None], bool]:
    """Let ``expert`` act from the environment's current state (``obs`` its observation) until success
    or ``max_steps``; executed arm actions get ``noise`` (DART), the clean action is recorded.

    Returns ``(rows, success)``; ``rows`` holds what :func:`write_demo` stores (but ``init_state``).
    """
    rows: dict[str, list] = {k: [] for k in ("actions", "states", "rewards", "dones", *hdf5.VIEW_KEYS, "ee_pos",
                                             "ee_ori", hdf5.EE_STATES, "gripper_states", "joint_states")}
    done = False
    for _ in range(max_steps):
        action = expert.act(env)
        executed = action.copy()
        if noise > 0:
            executed[:6] = np.clip(action[:6] + rng.normal(0.0, noise, 6), -1.0, 1.0)
        rows["states"].append(np.asarray(env.sim.get_state().flatten()))
        for k, v in _obs_row(obs).items():
            rows[k].append(v)
        if frames:
            for key, camera in zip(hdf5.VIEW_KEYS, (protocol.PRIMARY_CAMERA, protocol.WRIST_CAMERA), strict=True):
                rows[key].append(np.asarray(obs[camera], dtype=np.uint8))
        rows["actions"].append(action)
        obs, reward, done, _ = env.step(executed.tolist())
        rows["rewards"].append(float(reward))
        rows["dones"].append(int(done))
        if done:
            break
    return {k: np.stack(v) if v else None for k, v in rows.items()}, bool(done)


def record_demo(spec: DemoSpec) -> dict:
    """Run the expert until it succeeds (up to ``MAX_ATTEMPTS`` fresh initial states).

    Returns ``{"spec", "success", "attempts", "seconds", "data"}``; ``data`` (arrays of the
    successful episode, or None) is what :func:`write_demo` stores.
    """
    from .expert import PickPlaceExpert

    env = _env(spec)
    t0 = time.perf_counter()
    for attempt in range(MAX_ATTEMPTS):
        seed = spec.seed(attempt)
        np.random.seed(seed % (2**32))
        env.reset()
        init_state = np.asarray(env.sim.get_state().flatten(), dtype=np.float64)
        obs = env.set_init_state(init_state)
        for _ in range(protocol.WAIT_STEPS):
            obs, _, _, _ = env.step(list(protocol.DUMMY_ACTION))
        expert = PickPlaceExpert.for_env(env)
        data, done = run_expert(env, obs, expert, np.random.default_rng(seed), noise=spec.noise,
                                max_steps=spec.max_steps, frames=spec.frames)
        if done:
            data["init_state"] = init_state
            meta = {"seed": seed, "attempt": attempt, "regrasps": expert.regrasps, "noise": spec.noise}
            return {"spec": spec, "success": True, "attempts": attempt + 1, "seconds": time.perf_counter() - t0,
                    "data": data, "meta": meta}
    return {"spec": spec, "success": False, "attempts": MAX_ATTEMPTS, "seconds": time.perf_counter() - t0,
            "data": None, "meta": {}}


def demo_file(out_dir: Path, task_name: str) -> Path:
    return out_dir / f"{task_name}{hdf5.FILE_SUFFIX}"


@contextmanager
def open_for_append(path: Path, wait_s: float = LOCK_WAIT_S):
    """``h5py.File(path, "a")``, waiting while another process holds the file.

    Shards that record into the same task file (``training.takeover``) open it briefly, one at a
    time; HDF5's lock refuses a second opener with ``BlockingIOError`` instead of queueing it."""
    import h5py

    deadline = time.monotonic() + wait_s
    while True:
        try:
            f = h5py.File(path, "a")
            break
        except BlockingIOError as e:
            if time.monotonic() > deadline:
                raise JNDPatchError(f"{path} stayed locked by another process for {wait_s:.0f} s; stop the "
                                    f"other writer (or the reader holding it open) and rerun: a rerun "
                                    f"adds only what is missing") from e
            time.sleep(0.2)
    with f:
        yield f


def existing_demos(path: Path) -> set[int]:
    """Indices of the complete demonstrations a file holds (a torn one is removed)."""
    if not path.exists():
        return set()
    with open_for_append(path) as f:
        if "data" not in f:
            return set()
        have = set()
        for name in list(f["data"]):
            if not name.startswith("demo_"):
                continue
            if not f["data"][name].attrs.get(hdf5.COMPLETE, False):
                del f["data"][name]  # written when the process died
                continue
            have.add(hdf5.demo_index(name))
        return have


def _file_attrs(f, task, res: int) -> None:
    data = f.require_group("data")
    if "problem_info" in data.attrs:
        return
    data.attrs["problem_info"] = json.dumps({"problem_name": task.name, "domain_name": task.suite,
                                             "language_instruction": task.instruction})
    data.attrs["env_args"] = json.dumps({"type": 1, "env_name": "OffScreenRenderEnv", "env_kwargs": {
        "bddl_file_name": task.bddl_file, "camera_heights": res, "camera_widths": res,
        "camera_names": ["agentview", "robot0_eye_in_hand"]}})
    data.attrs["bddl_file_name"] = task.bddl_file
    data.attrs["macros_image_convention"] = "opengl"
    data.attrs["source"] = hdf5.WRITER


def write_demo(path: Path, task, result: dict) -> None:
    """Append one successful demonstration as ``data/demo_<index>`` (marked complete last)."""
    spec: DemoSpec = result["spec"]
    d = result["data"]
    with open_for_append(path) as f:
        _file_attrs(f, task, spec.res)
        g = f["data"].create_group(f"demo_{spec.index}")
        for k in ("actions", "states", "rewards", "dones"):
            g.create_dataset(k, data=d[k])
        g.create_dataset("robot_states", data=np.concatenate([d["gripper_states"], d["ee_pos"], d["ee_ori"]], 1))
        obs = g.create_group("obs")
        for k in ("ee_pos", "ee_ori", hdf5.EE_STATES, "gripper_states", "joint_states"):
            obs.create_dataset(k, data=d[k])
        for k in hdf5.VIEW_KEYS:
            if d[k] is not None:
                obs.create_dataset(k, data=d[k], chunks=(1, *d[k].shape[1:]), compression="gzip",
                                   compression_opts=4)
        g.attrs["num_samples"] = len(d["actions"])
        g.attrs["init_state"] = d["init_state"]
        for k, v in result["meta"].items():
            g.attrs[k] = v
        g.attrs[hdf5.COMPLETE] = True
        f["data"].attrs["num_demos"] = len([n for n in f["data"] if n.startswith("demo_")])


def _worker_init() -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ["LP_NUM_THREADS"] = "1"  # software EGL (llvmpipe): one render thread per worker
    os.environ["OMP_NUM_THREADS"] = "1"


def collect_demos(suite: str, task_ids: Sequence[int] | None, demos_per_task: int, out: str | os.PathLike, *,
                  res: int = protocol.ENV_RESOLUTION, noise: float = 0.1, workers: int = 1, frames: bool = True,
                  max_steps: int | None = None, progress: bool = True) -> dict:
    """Record what is missing for each task; returns a summary (also appended to ``collection.jsonl``)."""
    from tqdm.auto import tqdm

    from .env import load_tasks

    if demos_per_task < 1 or workers < 1 or res < 32 or not (np.isfinite(noise) and noise >= 0):
        raise JNDPatchError(f"need demos_per_task >= 1, workers >= 1, res >= 32 and a finite noise >= 0; got "
                            f"{demos_per_task}, {workers}, {res}, {noise}")
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    tasks = load_tasks(suite, list(task_ids) if task_ids is not None else None)
    limit = max_steps or protocol.suite_spec(suite).max_steps
    by_id = {t.task_id: t for t in tasks}
    specs = []
    for task in tasks:
        have = existing_demos(demo_file(out_dir, task.name)) if frames else set()
        specs += [DemoSpec(suite, task.task_id, i, task.bddl_file, noise, res, frames, limit)
                  for i in range(demos_per_task) if i not in have]
    # Tasks interleave in blocks of ORDER_BLOCK indices, so a run stopped early holds every task's first demos.
    specs.sort(key=lambda s: (s.index // ORDER_BLOCK, s.task_id, s.index))
    summary = {"suite": suite, "tasks": [t.task_id for t in tasks], "requested": len(specs), "recorded": 0,
               "failed": 0, "attempts": 0, "regrasps": 0, "steps": 0, "seconds": 0.0, "noise": noise, "res": res,
               "frames": frames}
    t0 = time.perf_counter()
    bar = tqdm(total=len(specs), unit="demo", disable=not progress, desc=f"demos {suite}")
    ctx = mp.get_context("spawn")
    with ctx.Pool(workers, initializer=_worker_init) as pool:
        for result in pool.imap_unordered(record_demo, specs):
            summary["attempts"] += result["attempts"]
            if result["success"]:
                summary["recorded"] += 1
                summary["regrasps"] += int(result["meta"]["regrasps"])
                summary["steps"] += len(result["data"]["actions"])
                if frames:
                    spec = result["spec"]
                    write_demo(demo_file(out_dir, by_id[spec.task_id].name), by_id[spec.task_id], result)
            else:
                summary["failed"] += 1
            bar.update(1)
            bar.set_postfix(ok=summary["recorded"], failed=summary["failed"])
    bar.close()
    summary["seconds"] = time.perf_counter() - t0
    ok = summary["recorded"]
    summary["success_rate_per_attempt"] = ok / summary["attempts"] if summary["attempts"] else float("nan")
    summary["seconds_per_demo"] = summary["seconds"] * workers / ok if ok else float("nan")
    with open(out_dir / "collection.jsonl", "a") as f:
        f.write(json.dumps(summary) + "\n")
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m jnd_patch.libero.demos", description=__doc__.split("\n")[0])
    p.add_argument("--suite", default="libero_object")
    p.add_argument("--task-ids", type=int, nargs="+", default=None, help="task ids (default: all)")
    p.add_argument("--demos-per-task", type=int, default=50)
    p.add_argument("--res", type=int, default=protocol.ENV_RESOLUTION, help="camera resolution (evaluation: 256)")
    p.add_argument("--noise", type=float, default=0.1, help="std of the Gaussian noise on executed arm actions")
    p.add_argument("--workers", type=int, default=1, help="simulator processes (at most 2 on a 2-core machine)")
    p.add_argument("--frames", choices=("all", "none"), default="all",
                   help="none: physics only, nothing written (measures the expert)")
    p.add_argument("--max-steps", type=int, default=None, help="expert steps per attempt (default: the suite's)")
    p.add_argument("--out", required=True, help="directory for the <task>_demo.hdf5 files")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    s = collect_demos(args.suite, args.task_ids, args.demos_per_task, args.out, res=args.res, noise=args.noise,
                      workers=args.workers, frames=args.frames == "all", max_steps=args.max_steps,
                      progress=not args.no_progress)
    print(json.dumps({k: v for k, v in s.items()}, indent=None))
    print(f"{s['recorded']} demos recorded, {s['failed']} failed; expert success per attempt "
          f"{s['success_rate_per_attempt']:.3f}; {s['seconds_per_demo']:.1f} s per demo per worker; "
          f"{s['regrasps']} regrasps")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())


__all__ = ["DemoSpec", "collect_demos", "demo_file", "existing_demos", "main", "open_for_append", "record_demo",
           "run_expert", "write_demo"]
