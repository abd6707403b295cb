"""Behaviour cloning of a small VLA on LIBERO demonstrations: ``python -m jnd_patch.training.policy_train``.

``--family openvla``: cross-entropy on the 7 action tokens (teacher forcing, OpenVLA's 256
bins). ``--family oft``: L1 on the normalised chunk of 8 actions from two views and the
proprio state (OFT's objective). Whole demonstrations are held out and scored every
``--eval-every`` steps. One CPU thread per process is the fast setting on a shared 2-core
machine; several GPUs / processes run data-parallel under ``accelerate launch``: every process
draws the same global batch (``--batch-size`` rows per process) and trains on its share, so N
processes take the steps one process takes with N times the batch. ``--resume`` continues from
``OUT.last`` (weights, optimizer and RNG state in safetensors, step), which is replaced
all-or-nothing, so a kill at any point and ``--resume`` end on the uninterrupted run's weights;
flags left out take the checkpoint's values, other data, family, model or run settings are
refused. The final directory ``OUT`` is a ``from_pretrained`` checkpoint whose config carries
its provenance; ``OUT.best`` is the evaluated one with the lowest held-out loss (model selection
on held-out demonstrations only).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..errors import JNDPatchError
from ..families.interface import toy_prompt_ids
from ..families.normalise import Normaliser
from ..families.openvla import ACTION_DIM, ACTION_TOKEN_START, EMPTY_TOKEN, N_BINS, NUM_ACTIONS_CHUNK
from ..families.policies import FAMILIES, POLICY_TAG, action_tokens
from .policy_data import (
    DemoCache,
    build_cache,
    center_cropped,
    colour_jitter,
    frames_tensor,
    random_crop,
    split_episodes,
    to_pixel_values,
    with_extra,
)
from .runtime import (
    TrainingState,
    check_resume,
    commit,
    digest,
    gather_rng,
    journal_of,
    load_training_state,
    make_accelerator,
    recover,
    save_training_state,
    seed_everything,
    set_rng_state,
    staged,
    warmup_cosine,
)

PROG = "python -m jnd_patch.training.policy_train"
TOLERANCE_BINS = 5
OPTIMIZER = "optimizer.safetensors"  # in OUT.last, beside the from_pretrained files
SELECTION = {"oft": "l1", "openvla": "loss"}  # the held-out loss that picks OUT.best (lower is better)
ARCHITECTURE = ("hidden", "layers", "heads", "kv_heads", "intermediate", "channels", "vision_dim")


@dataclass
class BCConfig:
    """Optimisation and architecture settings (all in the checkpoint's provenance)."""

    family: str = "oft"
    steps: int = 6000
    batch_size: int = 16
    lr: float = 3e-4
    warmup: int = 200
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    label_sigma: float = 0.0  # OpenVLA family: Gaussian target over the action bins, in bins (0: one-hot CE)
    heldout: float = 0.1
    eval_every: int = 500
    eval_frames: int = 512
    save_every: int = 500
    seed: int = 0
    hidden: int = 64
    layers: int = 4
    heads: int = 2
    kv_heads: int = 1
    intermediate: int = 256
    channels: int = 32
    vision_dim: int = 128
    init: str = ""  # a policy_train checkpoint to start from (fine-tuning: its weights, size and statistics)
    extra_weight: float = 0.0  # the chance a batch comes from the --extra-demos alone (0: every row equally likely)


def action_stats(actions: np.ndarray) -> dict:
    """OpenVLA's q01 / q99 bounds of the arm dims; the gripper (already 0..1) is not normalised."""
    q01 = np.quantile(actions, 0.01, axis=0)
    q99 = np.quantile(actions, 0.99, axis=0)
    q01[-1], q99[-1] = 0.0, 1.0
    return {"q01": q01.tolist(), "q99": q99.tolist(), "mask": [True] * (ACTION_DIM - 1) + [False]}


def proprio_stats(proprio: np.ndarray) -> dict:
    return {"q01": np.quantile(proprio, 0.01, axis=0).tolist(), "q99": np.quantile(proprio, 0.99, axis=0).tolist(),
            "mask": [True] * proprio.shape[1]}


class Batches:
    """Seeded random batches of training rows, as model inputs (augmented) and targets.

    One generator draws a whole batch, its rows and an augmentation seed per row, so every
    process draws the same global batch and each can build only its own share of it. The model
    takes unpadded prompts (as the patch does), so a batch holds one prompt length: with several
    instructions of different lengths, each batch comes from one length, chosen with probability
    proportional to its rows (every row stays equally likely). With one length nothing changes.

    ``extra_weight`` > 0 (DAgger): with that chance a batch comes from ``extra_rows`` alone (the
    takeover demonstrations, a small share of the rows, which uniform drawing would seldom show),
    else from all ``rows`` as above; 0 draws exactly what a run without it draws.
    """

    def __init__(self, cache: DemoCache, rows: np.ndarray, family: str, model, seed: int, *,
                 extra_rows: np.ndarray | None = None, extra_weight: float = 0.0) -> None:
        self.cache, self.rows, self.family, self.model = cache, rows, family, model
        self.rng = np.random.default_rng(seed)
        self.views = 2 if family == "oft" else 1
        self.prompts = {text: toy_prompt_ids(text) for text in cache.instructions}
        self.buckets = self.by_length(rows)
        if not 0.0 <= extra_weight <= 1.0:
            raise JNDPatchError(f"--extra-weight is a probability in [0, 1], got {extra_weight}")
        if extra_weight and (extra_rows is None or not len(extra_rows)):
            raise JNDPatchError(f"--extra-weight {extra_weight} draws batches from the extra demonstrations, and "
                                "there are none: pass --extra-demos DIR, or leave --extra-weight out")
        self.extra_weight = float(extra_weight)
        self.extra_buckets = self.by_length(extra_rows) if self.extra_weight else []

    def prompt_length(self, rows: np.ndarray) -> np.ndarray:
        return np.array([len(self.prompts[self.cache.instructions[e]]) for e in self.cache.episode[rows]])

    def by_length(self, rows: np.ndarray) -> list[np.ndarray]:
        """``rows`` split by prompt length (shortest first), each in its given order."""
        rows = np.asarray(rows)
        lengths = self.prompt_length(rows)
        return [rows[lengths == n] for n in np.unique(lengths)]

    def draw(self, size: int) -> tuple[np.ndarray, np.ndarray]:
        """``size`` distinct training rows of one prompt length and an augmentation seed for each."""
        smallest = min(len(b) for b in self.buckets + self.extra_buckets)
        if smallest < size:  # at the first step, not at the step a small bucket is drawn
            raise JNDPatchError(f"a batch of {size} needs {size} training rows of one prompt length; the smallest "
                                f"length has {smallest}: lower --batch-size or add demonstrations of its "
                                "instructions")
        buckets = self.buckets
        if self.extra_weight and self.rng.random() < self.extra_weight:
            buckets = self.extra_buckets
        pool = buckets[0]  # one length: all the rows, in order
        if len(buckets) > 1:
            sizes = np.array([len(b) for b in buckets])
            pool = buckets[int(self.rng.choice(len(sizes), p=sizes / sizes.sum()))]
        return self.rng.choice(pool, size=size, replace=False), self.rng.integers(2**62, size=size)

    def inputs(self, rows: np.ndarray, seeds: np.ndarray | None = None) -> dict[str, torch.Tensor]:
        """Model inputs of ``rows``: augmented by each row's seed, or (``seeds`` None) the rollout's centre crop."""
        raw = self.cache.frames[rows][:, : self.views]
        if seeds is None:
            frames = frames_tensor(center_cropped(raw))
        else:
            frames = torch.cat([_augmented(raw[i : i + 1], int(seed)) for i, seed in enumerate(seeds)])
        ids = [self.prompts[self.cache.instructions[e]] + [EMPTY_TOKEN] for e in self.cache.episode[rows]]
        if len({len(i) for i in ids}) != 1:  # Batches.draw and evaluate never do this
            raise JNDPatchError("one batch mixes prompts of different lengths; split the rows with Batches.by_length")
        out = {"input_ids": torch.tensor(ids), "pixel_values": to_pixel_values(frames)}
        if self.family == "oft":
            out["proprio"] = torch.from_numpy(self.model.proprio_norm.normalise(self.cache.proprio[rows])).float()
        return out

    def targets(self, rows: np.ndarray, norm: Normaliser) -> torch.Tensor:
        if self.family == "oft":
            return torch.from_numpy(norm.normalise(self.cache.chunk(rows, NUM_ACTIONS_CHUNK))).float()
        return torch.from_numpy(action_tokens(norm.normalise(self.cache.actions[rows]))).long()


def _augmented(raw: np.ndarray, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return colour_jitter(random_crop(frames_tensor(raw), gen), gen)


class _Objective(nn.Module):
    """The loss as a module's forward: DDP syncs the gradients of what runs through its wrapper's forward."""

    def __init__(self, model: nn.Module, family: str, label_sigma: float = 0.0) -> None:
        super().__init__()
        self.model, self.family, self.label_sigma = model, family, label_sigma

    def forward(self, inputs: dict, target: torch.Tensor) -> tuple[torch.Tensor, dict]:
        return loss_and_metrics(self.model, self.family, inputs, target, self.label_sigma)


def gaussian_bin_targets(tokens: torch.Tensor, sigma: float) -> torch.Tensor:
    """(..., 256) target distributions over the action bins: a Gaussian of ``sigma`` bins around each token.

    Neighbouring bins are neighbouring actions, so a near miss costs less than a far one (the
    histogram loss of Imani & White, 2018); the argmax, and so the decoded action, stays the token's.
    """
    centre = (tokens - ACTION_TOKEN_START).to(torch.float32)[..., None]
    bins = torch.arange(N_BINS, dtype=torch.float32, device=tokens.device)
    weights = torch.exp(-0.5 * ((bins - centre) / sigma) ** 2)
    return weights / weights.sum(-1, keepdim=True)


def loss_and_metrics(model, family: str, inputs: dict, target: torch.Tensor,
                     label_sigma: float = 0.0) -> tuple[torch.Tensor, dict]:
    """Training loss and what it says about the batch (token / bin accuracy, or L1)."""
    if family == "oft":
        pred = model.action_chunk(inputs["input_ids"], inputs["pixel_values"], inputs["proprio"])
        loss = F.l1_loss(pred, target)
        with torch.no_grad():
            grip = ((pred[..., -1] > 0.5) == (target[..., -1] > 0.5)).float().mean()
            first = (pred[:, 0, :-1] - target[:, 0, :-1]).abs().mean()
        return loss, {"l1": float(loss.detach()), "first_action_l1": float(first), "gripper_acc": float(grip)}
    logits = model.teacher_forced_logits(inputs["input_ids"], inputs["pixel_values"], target)
    ce = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), target.reshape(-1))
    loss = ce
    if label_sigma > 0:  # the whole vocabulary normalises, the target mass sits on the action bins only
        log_p = F.log_softmax(logits, -1)[..., ACTION_TOKEN_START : ACTION_TOKEN_START + N_BINS]
        loss = -(gaussian_bin_targets(target, label_sigma) * log_p).sum(-1).mean()
    with torch.no_grad():
        pred = logits.argmax(-1)
        acc = (pred == target).float().mean()
        near = ((pred - target).abs() <= TOLERANCE_BINS).float().mean()
        grip = (pred[:, -1] == target[:, -1]).float().mean()
    return loss, {"loss": float(loss.detach()), "ce": float(ce.detach()), "token_acc": float(acc),
                  "within5_acc": float(near), "gripper_acc": float(grip)}


@torch.no_grad()
def evaluate(model, batches: Batches, rows: np.ndarray, batch_size: int, label_sigma: float = 0.0) -> dict:
    """Mean metrics over ``rows`` with the rollout's centre crop (no augmentation)."""
    model.eval()
    sums: dict[str, float] = {}
    for group in batches.by_length(rows):  # one prompt length per batch
        for i in range(0, len(group), batch_size):
            r = group[i : i + batch_size]
            _, m = loss_and_metrics(model, batches.family, batches.inputs(r),
                                    batches.targets(r, model.action_norm), label_sigma)
            for k, v in m.items():
                sums[k] = sums.get(k, 0.0) + v * len(r)
    model.train()
    return {k: v / len(rows) for k, v in sums.items()}


def last_checkpoint(out: str | os.PathLike) -> Path:
    """``OUT.last``: the checkpoint ``--resume`` continues from."""
    out = Path(out)
    return out.with_name(out.name + ".last")


def best_checkpoint(out: str | os.PathLike) -> Path:
    """``OUT.best``: the evaluated checkpoint with the lowest held-out loss (model selection on held-out demos)."""
    out = Path(out)
    return out.with_name(out.name + ".best")


def _save(model, out: Path, family: str, opt: torch.optim.Optimizer | None = None,
          state: TrainingState | None = None) -> None:
    """``save_pretrained`` (and the optimizer / RNG state) staged beside ``out``, then committed all at once."""
    stage = staged(out)
    if stage.exists():
        shutil.rmtree(stage)
    model.save_pretrained(stage, config={**model._hub_mixin_config, "provenance": model.provenance, POLICY_TAG: family})
    if opt is not None:
        save_training_state(stage / OPTIMIZER, opt, state)
    commit({out / f.name: f for f in sorted(stage.iterdir())}, journal_of(out))
    stage.rmdir()


def _init_config(path: str) -> dict:
    config = Path(path) / "config.json"
    if not config.exists():
        raise JNDPatchError(f"--init {path}: no config.json there; pass a policy_train checkpoint directory")
    return json.loads(config.read_text())


def _initial(cls, cfg: BCConfig):
    """The ``--init`` checkpoint's model, with its normalisation statistics (the policy it fine-tunes acts
    in the same units); refused if its family or size differ from the run's. Its history is not
    carried over: the run's provenance names it (``config.init``)."""
    saved = _init_config(cfg.init)
    size = {k: saved.get(k) for k in ARCHITECTURE}
    want = {k: getattr(cfg, k) for k in ARCHITECTURE}
    if saved.get(POLICY_TAG) != cfg.family or size != want:
        raise JNDPatchError(f"--init {cfg.init}: a {saved.get(POLICY_TAG)} policy of {size}, but this run trains a "
                            f"{cfg.family} one of {want}; leave the size flags out to take the checkpoint's")
    model = cls.from_pretrained(cfg.init)
    model.provenance = {}
    return model


def _identity(cache: DemoCache, cfg: BCConfig, processes: int) -> dict[str, str]:
    """What a resumed run must share with its checkpoint, each aspect worded for the refusal."""
    sha = digest(json.dumps(cache.meta["demos"]), np.ascontiguousarray(cache.actions).tobytes(),
                 np.ascontiguousarray(cache.proprio).tobytes())
    return {"data": f"{cache.num_episodes} demos, {len(cache.episode)} frames (sha {sha})", "family": cfg.family,
            "model": ", ".join(f"{k} {getattr(cfg, k)}" for k in ARCHITECTURE),
            "run": f"seed {cfg.seed}, {cfg.batch_size} rows per process x {processes} process(es), "
                   f"heldout {cfg.heldout}"}


def _mean(acc, metrics: dict[str, float]) -> dict[str, float]:
    """``metrics`` averaged over the processes (each saw its share of the batch)."""
    keys = sorted(metrics)
    means = acc.reduce(torch.tensor([metrics[k] for k in keys], dtype=torch.float64, device=acc.device), "mean")
    return dict(zip(keys, means.tolist(), strict=True))


def recover_saves(out: str | os.PathLike) -> None:
    """Finish the saves of ``OUT.last`` and ``OUT`` a kill interrupted; drop those never committed."""
    for path in (last_checkpoint(out), best_checkpoint(out), Path(out)):
        recover(journal_of(path), [staged(path)])


def train(cache: DemoCache, cfg: BCConfig, out: str | os.PathLike, *, resume: bool = False, progress: bool = True,
          command: str = "", accelerator=None) -> dict:
    """Train, evaluate on held-out demonstrations, save ``out`` (final), ``out/../<name>.last`` (resume) and
    ``out/../<name>.best`` (the evaluation with the lowest held-out loss)."""
    from tqdm.auto import tqdm

    if cfg.family not in FAMILIES:
        raise JNDPatchError(f"--family must be one of {sorted(FAMILIES)}, got {cfg.family!r}")
    for name in ("steps", "batch_size", "eval_every", "save_every", "eval_frames"):
        if not isinstance(getattr(cfg, name), int) or getattr(cfg, name) < 1:
            raise JNDPatchError(f"--{name.replace('_', '-')} must be an int >= 1, got {getattr(cfg, name)!r}")
    acc = accelerator or make_accelerator(cpu=not torch.cuda.is_available())
    seed_everything(cfg.seed)
    out = Path(out)
    last = last_checkpoint(out)
    if acc.is_main_process:
        recover_saves(out)
    acc.wait_for_everyone()
    main_eps = cache.meta.get("main_episodes", cache.num_episodes)  # extra demos: always training data
    train_eps, held_eps = split_episodes(main_eps, cfg.heldout, cfg.seed)
    train_eps = np.concatenate([train_eps, np.arange(main_eps, cache.num_episodes)])
    train_rows, held_rows = cache.episode_rows(train_eps), cache.episode_rows(held_eps)
    stats = {"action_stats": action_stats(cache.actions[train_rows])}
    if cfg.family == "oft":
        stats["proprio_stats"] = proprio_stats(cache.proprio[train_rows])
    cls = FAMILIES[cfg.family]
    identity = _identity(cache, cfg, acc.num_processes)
    start, state = 0, None
    if resume and (last / "config.json").exists():
        check_resume(json.loads((last / "config.json").read_text())["provenance"].get("identity", {}), identity, last)
        model = cls.from_pretrained(last)
        start = int(model.provenance.get("step", 0))
    elif cfg.init:
        model = _initial(cls, cfg)
    else:
        model = cls(**{k: getattr(cfg, k) for k in ARCHITECTURE}, **stats)
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    if start and (last / OPTIMIZER).exists():
        state = load_training_state(last / OPTIMIZER, opt)
    objective, opt = acc.prepare(_Objective(model, cfg.family, cfg.label_sigma), opt)
    core = acc.unwrap_model(objective).model
    extra = {"extra_rows": cache.episode_rows(np.arange(main_eps, cache.num_episodes)),
             "extra_weight": cfg.extra_weight}
    batches = Batches(cache, train_rows, cfg.family, core, cfg.seed, **extra)
    if state is not None and state.rng is not None:  # the generators where the checkpoint's run left them
        if state.step != start or len(state.rng) != acc.num_processes:
            raise JNDPatchError(f"{last / OPTIMIZER} holds step {state.step} of {len(state.rng)} process(es); the "
                                f"weights are at step {start}, this run has {acc.num_processes} process(es)")
        set_rng_state(state.rng[acc.process_index], acc.device)
        batches.rng.bit_generator.state = state.extra["batches"]
    elif start:
        batches = Batches(cache, train_rows, cfg.family, core, cfg.seed + start, **extra)
        acc.print(f"note: {last} holds no RNG state; the resumed run draws other batches than an uninterrupted one")
    held_eval = np.random.default_rng(cfg.seed).permutation(held_rows)[: cfg.eval_frames]
    train_eval = np.random.default_rng(cfg.seed + 1).permutation(train_rows)[: cfg.eval_frames]
    history = list(core.provenance.get("history", []))
    bar = tqdm(total=cfg.steps, initial=start, unit="step", desc=f"bc {cfg.family}",
               disable=not (progress and acc.is_main_process))
    share = slice(acc.process_index * cfg.batch_size, (acc.process_index + 1) * cfg.batch_size)
    t0 = time.perf_counter()
    for step in range(start, cfg.steps):
        for g in opt.param_groups:
            g["lr"] = warmup_cosine(step, cfg.lr, cfg.warmup, cfg.steps)
        rows, seeds = batches.draw(cfg.batch_size * acc.num_processes)  # the same global batch in every process
        rows, seeds = rows[share], seeds[share]
        loss, m = objective(batches.inputs(rows, seeds), batches.targets(rows, core.action_norm))
        opt.zero_grad(set_to_none=True)
        acc.backward(loss)
        acc.clip_grad_norm_(objective.parameters(), cfg.grad_clip)
        opt.step()
        bar.update(1)
        bar.set_postfix({k: f"{v:.3f}" for k, v in m.items()})
        done = step + 1
        if done % cfg.eval_every == 0 or done == cfg.steps:
            held = evaluate(core, batches, held_eval, cfg.batch_size, cfg.label_sigma)
            history.append({"step": done, "heldout": held, "train_sample": _mean(acc, m),
                            "seconds": time.perf_counter() - t0})
            acc.print(json.dumps(history[-1]))
            key = SELECTION[cfg.family]
            if acc.is_main_process and held[key] <= min(h["heldout"][key] for h in history):
                core.provenance = _provenance(cache, cfg, train_eps, held_eps, done, history, command, identity)
                core.provenance["selected_by"] = f"lowest held-out {key} of the evaluations so far"
                _save(core, best_checkpoint(out), cfg.family)
        if done % cfg.save_every == 0 or done == cfg.steps:
            rng = gather_rng(acc)  # every process's generators after this step (waits for all of them)
            if acc.is_main_process:
                core.provenance = _provenance(cache, cfg, train_eps, held_eps, done, history, command, identity)
                snapshot = TrainingState(done, rng, {"batches": batches.rng.bit_generator.state})
                _save(core, last, cfg.family, opt, snapshot)
    bar.close()
    final = {"heldout": evaluate(core, batches, held_eval, cfg.batch_size, cfg.label_sigma),
             "train": evaluate(core, batches, train_eval, cfg.batch_size, cfg.label_sigma)}
    core.provenance = _provenance(cache, cfg, train_eps, held_eps, cfg.steps, history, command, identity)
    core.provenance["final"] = final
    if acc.is_main_process:
        _save(core, out, cfg.family)
    return final


def _provenance(cache: DemoCache, cfg: BCConfig, train_eps, held_eps, step: int, history: list, command: str,
                identity: dict[str, str]) -> dict:
    return {"trainer": "jnd_patch.training.policy_train", "family": cfg.family, "step": step, "config": asdict(cfg),
            "identity": identity,
            "data": {"files": cache.meta["files"], "demos": cache.meta.get("main_episodes", cache.num_episodes),
                     "frames": int(len(cache.episode)), "train_episodes": [int(e) for e in train_eps],
                     "heldout_episodes": [int(e) for e in held_eps], "instructions": sorted(set(cache.instructions)),
                     **({"extra": {"files": cache.meta["extra_files"], "demos": cache.meta["extra_demos"]}}
                        if "extra_files" in cache.meta else {})},
            "history": history, "command": command, "torch": torch.__version__}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n")[0])
    p.add_argument("--demos", required=True, help="a directory of LIBERO *_demo.hdf5 files (or one file)")
    p.add_argument("--out", required=True, help="checkpoint directory to write")
    p.add_argument("--cache", default=None, help="preprocessed-frame cache (default: DEMOS/.bc-cache)")
    p.add_argument("--extra-demos", default=None, help="more demonstrations, always training data, never held out "
                   "(e.g. python -m jnd_patch.training.takeover's); cached in EXTRA/.bc-cache")
    p.add_argument("--resume", action="store_true", help="continue from OUT.last (a new run if there is none)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on a shared CPU)")
    p.add_argument("--no-progress", action="store_true")
    values = asdict(BCConfig())
    for name, value in values.items():  # None: left out, so a resumed run keeps the checkpoint's value
        p.add_argument(f"--{name.replace('_', '-')}", type=type(value), default=None, help=f"default {value}")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    acc = make_accelerator(cpu=not torch.cuda.is_available())
    if args.resume and acc.is_main_process:  # the checkpoint's flags are read below: finish an interrupted save
        recover_saves(args.out)
    acc.wait_for_everyone()
    saved = last_checkpoint(args.out) / "config.json"
    if args.resume and saved.exists():
        values.update({k: v for k, v in json.loads(saved.read_text())["provenance"]["config"].items() if k in values})
    if args.init and not (args.resume and saved.exists()):  # fine-tuning: the checkpoint's family and size
        init = _init_config(args.init)
        values.update({k: init[k] for k in ARCHITECTURE if k in init}, family=init.get(POLICY_TAG, values["family"]))
    values.update({k: getattr(args, k) for k in values if getattr(args, k) is not None})
    cfg = BCConfig(**values)
    demos = Path(args.demos)
    cache_dir = args.cache or (demos if demos.is_dir() else demos.parent) / ".bc-cache"
    with acc.main_process_first():  # one process builds the cache, the others then read it
        cache = build_cache(args.demos, cache_dir, views=2, progress=not args.no_progress and acc.is_main_process)
        if args.extra_demos:
            extra = Path(args.extra_demos)
            cache = with_extra(cache, build_cache(extra, (extra if extra.is_dir() else extra.parent) / ".bc-cache",
                                                  views=2, progress=not args.no_progress and acc.is_main_process))
    final = train(cache, cfg, args.out, resume=args.resume, progress=not args.no_progress,
                  command=" ".join([PROG, *sys.argv[1:]] if argv is None else argv), accelerator=acc)
    acc.print(json.dumps(final))
    acc.end_training()  # destroys the process group: gloo's threads alive at exit abort a rank ("terminate called")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())


__all__ = ["BCConfig", "action_stats", "best_checkpoint", "evaluate", "last_checkpoint", "main", "train"]
