"""The rollout driver behind ``examples/libero_rollout.py``: settings sweep, sharding, resumable
JSONL records, tables. One episode is :func:`jnd_patch.libero.episode.run_episode`; what a run is
asked to do is :class:`jnd_patch.libero.config.RolloutConfig`.
"""

from __future__ import annotations

import gc
import time
import traceback
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from ..errors import JNDPatchError
from ..estimators import load_estimator
from ..families.loading import TINY, Policy, load_policy, policy_dtype, resolve_device
from ..pages import cpu_model
from ..patch import apply
from ..settings import canonical_options
from . import protocol
from .config import VANILLA, RolloutConfig, Setting, check_config, expand
from .env import LiberoTask, load_tasks
from .episode import EpisodeResult, episode_seed, run_episode
from .metrics import TIMING_NAMES, QueryTimer
from .records import (
    EPISODE_GLOB,
    append_record,
    episode_key,
    file_digest,
    fingerprint_id,
    missing_shards,
    owns,
    read_records,
    shard_file,
    weights_digest,
)
from .splits import with_init_states
from .tables import TINY_WARNING, markdown, row_warnings, summarize, write_results


def default_loader(name: str, *, device: torch.device, dtype: str | None, suite: str) -> Policy:
    return load_policy(name, device=device, dtype=dtype, suite=suite, unnorm_key=suite)


def is_random_stand_in(name: str) -> bool:
    return name in TINY


@dataclass
class _Loaded:
    name: str  # the checkpoint
    suite: str  # whose dataset statistics (unnorm_key, OFT proprio) ``policy`` uses
    policy: Policy
    estimator: Any
    est_path: str | None
    timer: QueryTimer
    random_weights: bool


class _StopRun(Exception):
    """A second Ctrl-C: stop after what is recorded."""


def shard_episodes(tasks: list, trials: int, shard: tuple[int, int]) -> list[tuple[Any, int]]:
    """The (task, trial) pairs of ``tasks`` x ``range(trials)`` that ``shard`` runs (``records.owns``)."""
    return [(t, trial) for t in tasks for trial in range(trials) if owns((t.task_id, trial), shard)]


class Rollout:
    """One run of the driver (see :func:`run_rollouts`)."""

    def __init__(self, cfg: RolloutConfig, loader: Callable[..., Policy] = default_loader,
                 recorder: Any = None) -> None:
        check_config(cfg)
        if cfg.save_frames is not None and recorder is None:
            raise JNDPatchError(
                "--save-frames needs a recorder: pass recorder=jnd_patch.viz.EpisodeRecorder(cfg.save_frames, "
                "every=cfg.save_every) to run_rollouts (examples/libero_rollout.py does)"
            )
        self.cfg, self.loader = cfg, loader
        self.device = resolve_device(cfg.device)
        if cfg.threads is not None or self.device.type == "cpu":
            # The simulator renders (llvmpipe) in this process on the same cores; a multi-threaded
            # torch then spin-waits against it (measured here: 5 s instead of 0.15 s per tiny query).
            torch.set_num_threads(cfg.threads or 1)
        self.dtype = None if cfg.dtype == "auto" else cfg.dtype  # load_policy's default: bf16 for 7B on CUDA
        self.out = Path(cfg.out)
        self.path = shard_file(self.out, cfg.shard)
        self.loaded: _Loaded | None = None
        self.recorder = recorder if cfg.save_frames is not None else None
        self._fingerprints: dict[tuple[str, bool], tuple[dict, dict, dict]] = {}
        self.succeeded = self.finished = 0

    # ---- loading ------------------------------------------------------------------------
    def load(self, suite: str) -> _Loaded:
        """The policy and estimator for ``suite``.

        The checkpoint is reloaded only when ``{suite}`` names another one; then the previous
        model is dropped first (and CUDA's cache emptied) so two never sit in memory. One
        checkpoint for several suites keeps its weights and switches to the suite's dataset
        statistics (``Policy.for_suite``: unnorm_key = suite, as the public evaluation sets it).
        """
        name, est_path = expand(self.cfg.model, suite), self._estimator_path(suite)
        cur = self.loaded
        if cur is not None and (cur.name, cur.suite, cur.est_path) == (name, suite, est_path):
            return cur
        if cur is not None and cur.name == name:
            policy, fresh = cur.policy.for_suite(suite), False
            estimator = cur.estimator if cur.est_path == est_path else None
        else:
            self.loaded = cur = None
            self._release()
            policy, estimator, fresh = self.loader(name, device=self.device, dtype=self.dtype, suite=suite), None, True
        if est_path and estimator is None:
            estimator = load_estimator(est_path, device=self.device)
        self._preflight(name, policy, estimator, est_path)
        timer = cur.timer if cur is not None else QueryTimer(policy.device)
        loaded = _Loaded(name, suite, policy, estimator, est_path, timer, is_random_stand_in(name))
        if fresh:
            self._warm_up(loaded)
            self._say(f"model {name}: {policy.family}, {policy.views} view(s), chunk {policy.chunk}, "
                      f"{self.device} {policy.dtype_name}; latency by "
                      f"{TIMING_NAMES[loaded.timer.method]}")
            if loaded.random_weights:
                self._say(TINY_WARNING.replace("**", ""))
        self.loaded = loaded
        return loaded

    def _estimator_path(self, suite: str) -> str | None:
        """The suite's estimator, when a compressed setting or a vanilla heatmap needs it."""
        wanted = any(s.policy != VANILLA for s in self.cfg.settings()) or self.cfg.save_frames is not None
        return expand(self.cfg.estimator, suite) if wanted else None

    def _release(self) -> None:
        """Free the memory of a dropped model before the next one loads."""
        gc.collect()
        if self.device.type == "cuda":
            torch.cuda.empty_cache()

    def _preflight(self, name: str, policy: Policy, estimator: Any, est_path: str | None) -> None:
        """Apply and remove every setting once, so a bad setting fails now, not after hours."""
        for s in self.cfg.settings():
            if s.policy == VANILLA:
                continue
            try:
                self._apply(policy, estimator, s).remove()
            except JNDPatchError as exc:
                raise type(exc)(
                    f"setting {s.label} on --model {name}" + (f" with --estimator {est_path}" if est_path else "")
                    + f": {exc}"
                ) from exc

    def _warm_up(self, loaded: _Loaded) -> None:
        """One untimed query (lazy initialisation, CUDA kernels) before anything is measured."""
        p = loaded.policy
        blank = [np.full((protocol.MODEL_RESOLUTION, protocol.MODEL_RESOLUTION, 3), 127, np.uint8)] * p.views
        p.predict(blank, "warm up", np.zeros(8) if p.uses_proprio else None)

    def _say(self, text: str) -> None:
        tqdm.write(text)

    # ---- the loop -----------------------------------------------------------------------
    def run(self) -> list[dict[str, Any]]:
        cfg = self.cfg
        tasks = {s: with_init_states(load_tasks(s, cfg.task_ids), cfg.init_states, expand(cfg.model, s), cfg.trials)
                 for s in cfg.suites}
        for s, ts in tasks.items():
            for t in ts:
                if cfg.trials > t.num_trials:
                    raise JNDPatchError(f"--trials {cfg.trials}: {s} task {t.task_id} has only {t.num_trials} "
                                        "initial states")
        done = {r["key"]: r for r in read_records(self.out)}
        mine = shard_episodes([t for s in cfg.suites for t in tasks[s]], cfg.trials, cfg.shard)
        todo = [(t, trial, s) for t, trial in mine for s in cfg.settings() if self._needed(done, t, trial, s)]
        self._say(f"{len(todo)} episode(s) to run in shard {cfg.shard[0]}/{cfg.shard[1]} "
                  f"({len(mine) * len(cfg.settings()) - len(todo)} already recorded in {self.out}); "
                  f"records -> {self.path}")
        bar = tqdm(total=len(todo), unit="episode", disable=not cfg.progress, dynamic_ncols=True)
        stopped = False
        try:
            for task in dict.fromkeys(t for t, _, _ in todo):
                self._run_task(task, [(tr, s) for t, tr, s in todo if t is task], bar)
                task.close()
        except _StopRun:
            stopped = True
        finally:
            bar.close()
            for ts in tasks.values():
                for t in ts:
                    t.close()
        rows = self.report()
        if stopped:
            self._say("stopped by a second Ctrl-C; every finished episode is recorded. Rerun the command to resume "
                      "(the interrupted episode reruns too)")
            raise KeyboardInterrupt
        return rows

    def _run_task(self, task: LiberoTask, items: list[tuple[int, Setting]], bar: tqdm) -> None:
        """One task's episodes (no reference to the loaded model outlives the call, so the next
        suite's checkpoint does not load beside it)."""
        loaded = self.load(task.suite)
        for setting in dict.fromkeys(s for _, s in items):
            with self._patched(loaded, setting) as handle:
                for trial in [tr for tr, s in items if s == setting]:
                    self._episode(loaded, task, trial, setting, handle)
                    bar.update(1)
                    if self.finished:
                        bar.set_postfix_str(f"success {self.succeeded}/{self.finished} "
                                            f"({100 * self.succeeded / self.finished:.1f}%)")

    def _needed(self, done: dict[str, dict], task: LiberoTask, trial: int, s: Setting) -> bool:
        """Not recorded yet, interrupted (always rerun), or failed with an error and --retry-errors."""
        rec = done.get(self._key(task, trial, s))
        return (rec is None or bool(rec.get("interrupted"))
                or (self.cfg.retry_errors and rec["error"] is not None))

    def _key(self, task: LiberoTask, trial: int, s: Setting) -> str:
        return episode_key(model=self.cfg.model, suite=task.suite, task_id=task.task_id, trial=trial, policy=s.policy,
                           ratio=s.ratio, ranker=s.ranker, fingerprint=self._fingerprint(task.suite, s)[0])

    def _fingerprint(self, suite: str, s: Setting) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
        """``(full, row, base)`` fingerprints of an episode's settings.

        ``base``: dtype, device type, step limit, seed, a local checkpoint's weights digest (what
        vanilla depends on); ``row``: plus the estimator template and patch options (a table row);
        ``full``: plus this suite's estimator file and its sha256 (the record key). Device type,
        not index: the shards of one run on ``cuda:0..7`` are one setting.
        """
        cache = self._fingerprints.get((suite, s.policy == VANILLA))
        if cache is not None:
            return cache
        dtype = policy_dtype(expand(self.cfg.model, suite), self.device, self.dtype)  # what actually runs
        base = {"dtype": str(dtype).removeprefix("torch."), "device": self.device.type,
                "max_steps": self.cfg.max_steps, "seed": self.cfg.seed}
        weights = weights_digest(expand(self.cfg.model, suite))
        if weights is not None:  # a local checkpoint: its weights, not only its path, name the episodes
            base["weights_sha256"] = weights
        if self.cfg.init_states != "benchmark":  # other initial states: other episodes (benchmark keys unchanged)
            base["init_states"] = self.cfg.init_states
        row, full = dict(base), dict(base)
        if s.policy != VANILLA:
            # as checked, not as typed: margin=1 and margin=1.0 are one row
            options = {k: repr(v) for k, v in canonical_options(self.cfg.options).items()}
            row |= {"estimator": self.cfg.estimator, "options": options}
            est = expand(self.cfg.estimator, suite)
            full = {**row, "estimator_file": est, "estimator_sha256": file_digest(est) if est else None}
        self._fingerprints[(suite, s.policy == VANILLA)] = (full, row, base)
        return full, row, base

    def _apply(self, policy: Policy, estimator: Any, s: Setting) -> Any:
        """Patch for setting ``s``; each episode reseeds the handle (``episode_seed``)."""
        options = {"seed": self.cfg.seed, **self.cfg.options}
        return apply(policy.model, estimator, policy=s.policy, ratio=s.ratio, ranker=s.ranker,
                     layout=policy.layout, **options)

    @contextmanager
    def _patched(self, loaded: _Loaded, s: Setting) -> Iterator[Any]:
        if s.policy == VANILLA:
            yield None
            return
        handle = self._apply(loaded.policy, loaded.estimator, s)
        try:
            yield handle
        finally:
            handle.remove()

    def _episode(self, loaded: _Loaded, task: LiberoTask, trial: int, s: Setting, handle: Any) -> None:
        result, error, interrupted = EpisodeResult(), None, False
        t0 = time.perf_counter()
        try:
            run_episode(loaded.policy, task, trial, handle=handle, max_steps=self.cfg.max_steps,
                        recorder=self.recorder, timer=loaded.timer, result=result, estimator=loaded.estimator,
                        seed=episode_seed(self.cfg.seed, task.suite, task.task_id, trial))
        except KeyboardInterrupt:
            error, interrupted = "KeyboardInterrupt: interrupted by the user (Ctrl-C)", True
            task.close()
        except Exception as exc:  # one crashed episode is a recorded failure; the run goes on
            error = f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=-4)}"
            task.close()
            self._say(f"{task.suite} task {task.task_id} trial {trial} {s.label}: crashed, recorded as failed: "
                      f"{type(exc).__name__}: {exc}")
        frames = sheet = None
        if self.recorder is not None and len(self.recorder):
            outcome = "interrupted" if interrupted else "success" if result.success and error is None else "failure"
            name = f"{task.suite}_task{task.task_id}_trial{trial}_{s.policy}_{s.ratio:g}_{s.ranker}_{outcome}"
            try:
                frames = str(self.recorder.finish(name))
                sheet = str(self.recorder.last_sheet)
            except Exception as exc:  # pictures are a by-product: the episode's record must still be written
                self._say(f"--save-frames: {name} not written: {type(exc).__name__}: {exc}")
        self._record(loaded, task, trial, s, result, error, interrupted, (frames, sheet), time.perf_counter() - t0)
        if interrupted:
            self._wait_for_second_interrupt(task, trial)

    def _wait_for_second_interrupt(self, task: LiberoTask, trial: int) -> None:
        self._say(f"Ctrl-C: {task.suite} task {task.task_id} trial {trial} recorded as interrupted (not counted; "
                  "a resumed run reruns it). "
                  "Press Ctrl-C again within 3 s to stop the run; otherwise it continues.")
        try:
            time.sleep(3.0)
        except KeyboardInterrupt:
            raise _StopRun() from None

    def _record(self, loaded: _Loaded, task: LiberoTask, trial: int, s: Setting, result: EpisodeResult,
                error: str | None, interrupted: bool, pictures: tuple[str | None, str | None], wall_s: float) -> None:
        q = result.queries
        success = result.success and error is None
        full, row, base = self._fingerprint(task.suite, s)
        rec = {
            "key": self._key(task, trial, s), "fingerprint": full, "setting": row, "row_id": fingerprint_id(row),
            "base_id": fingerprint_id(base), "interrupted": interrupted,
            "episode_seed": episode_seed(self.cfg.seed, task.suite, task.task_id, trial),
            "model": self.cfg.model, "checkpoint": loaded.name, "unnorm_key": loaded.policy.unnorm_key,
            "family": loaded.policy.family, "random_weights": loaded.random_weights,
            "suite": task.suite, "task_id": task.task_id, "task": task.name, "instruction": task.instruction,
            "trial": trial, "policy": s.policy, "ratio": s.ratio, "ranker": s.ranker, "seed": self.cfg.seed,
            "estimator": expand(self.cfg.estimator, task.suite) if s.policy != VANILLA else None,
            "success": success, "steps": result.steps, "actions_sha256": result.actions_sha256,
            "max_steps": self.cfg.max_steps, "chunk": loaded.policy.chunk,
            "error": error, "queries": len(q),
            "latency_ms": [x.latency_ms for x in q], "flops": [x.flops for x in q],
            "relative_flops": [x.relative_flops for x in q], "achieved": [x.achieved for x in q],
            "prefill_tokens": loaded.policy.prefill_tokens(task.instruction),
            "timing": result.timing, "device": str(self.device), "cpu": cpu_model(), "dtype": loaded.policy.dtype_name,
            "shard": list(self.cfg.shard), "frames": pictures[0], "sheet": pictures[1], "wall_s": wall_s,
            "finished_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        }
        append_record(self.path, rec)
        if not interrupted:
            self.finished += 1
            self.succeeded += int(success)

    def report(self) -> list[dict[str, Any]]:
        """Tables of everything recorded in ``out`` (written to results.json/.md when unsharded)."""
        if self.cfg.shard[1] == 1:
            rows, text = write_results(self.out)
            self._say(f"\n{text}\nresults -> {self.out / 'results.md'}, {self.out / 'results.json'}")
            return rows
        rows = summarize(read_records(self.out))
        self._say(f"\n{markdown(rows)}\nshard {self.cfg.shard[0]}/{self.cfg.shard[1]} done; when every shard has "
                  f"finished, build the tables with: --merge --out {self.out}")
        return rows


def run_rollouts(cfg: RolloutConfig, loader: Callable[..., Policy] = default_loader,
                 recorder: Any = None) -> list[dict[str, Any]]:
    """Run (or resume) the rollouts of ``cfg``; returns the table rows of everything in ``cfg.out``.

    ``recorder`` draws the episodes when ``cfg.save_frames`` is set (``jnd_patch.viz.EpisodeRecorder``).

    Raises ``KeyboardInterrupt`` after writing the tables when stopped by a second Ctrl-C.
    """
    protocol.set_seed(cfg.seed)
    return Rollout(cfg, loader, recorder).run()


def merge_results(out_dir: str | Path) -> tuple[list[dict[str, Any]], str]:
    """Merge every shard's JSONL in ``out_dir`` into results.json and results.md; prints a warning
    for each missing shard file and each row with fewer episodes than the others."""
    out_dir = Path(out_dir)
    if not any(out_dir.glob(EPISODE_GLOB)):
        raise JNDPatchError(f"--merge: no episodes*.jsonl in {out_dir}; run the rollouts with --out {out_dir} first")
    rows, text = write_results(out_dir)
    for name in missing_shards(out_dir):
        print(f"warning: --merge: {out_dir / name} is missing (that shard has not run or wrote nothing yet)")
    for line in row_warnings(rows):
        print(f"warning: --merge: {line}")
    return rows, text
