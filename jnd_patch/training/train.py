"""Train an Action-JND estimator against a frozen VLA: ``python -m jnd_patch.training.train``.

One CPU or GPU as is; many GPUs data-parallel under ``accelerate launch`` (each rank streams
every n-th observation of the shards, gradients are averaged by accelerate / DDP; ``--batch-size``
is per process). The VLA is frozen (bf16 on GPU, fp32 on CPU), the estimator trains in fp32.
Checkpoints are estimator ``.safetensors`` files whose config carries the objective, the data and
the step in ``training``; the optimizer state, the step and every process's RNG state sit beside
them in ``<name>.optim.safetensors`` (tensors + JSON metadata, never pickle). The two change
together (``jnd_patch.training.runtime.commit``), so ``--resume`` after a kill at any point, even
mid-save, ends on the weights the uninterrupted run would have; flags left out take the
checkpoint's values, and other data, layout, model or run settings are refused.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import os
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn
from transformers import LlamaConfig

from ..cli import add_arguments, flag, given
from ..errors import JNDPatchError
from ..estimators.io import load_estimator, save_estimator
from ..estimators.model import EstimatorConfig, JNDEstimator
from ..families import architectures
from ..families.loading import TINY, load_policy
from ..layout import resolve_model
from .data import ObservationSample, ShardDataset, describe_shards, list_shards
from .objective import Objective, PolicyInputs, is_continuous, jnd_loss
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
    weights_digest,
)


@dataclass
class TrainConfig:
    """Optimisation settings (the loss weights are in ``objective``)."""

    steps: int = field(default=1000, metadata=flag(help="optimizer steps (in all, counting a resumed run's)"))
    batch_size: int = field(default=8, metadata=flag(help="observations per process per step"))
    lr: float = field(default=3e-4, metadata=flag(help="AdamW learning rate"))
    weight_decay: float = field(default=0.0, metadata=flag(help="AdamW weight decay"))
    grad_clip: float = field(default=1.0, metadata=flag(help="gradient-norm clip (0: none)"))
    objective: Objective = field(default_factory=Objective, metadata=flag(hidden=True))  # its own flags
    views: tuple[int, ...] | None = field(default=None, metadata=flag(
        nargs="+", type=int, convert=lambda v: None if not v else tuple(v), help="train only these estimator views"))
    log_every: int = field(default=1, metadata=flag(help="progress-bar update every k steps"))
    save_every: int = field(default=0, metadata=flag(help="checkpoint every k steps (0: at the end only)"))
    seed: int = field(default=0, metadata=flag(help="seed of the initialisation and of the data order"))

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1 or self.lr <= 0:
            raise JNDPatchError(f"steps and batch_size must be >= 1 and lr > 0, got {self}")


@dataclass
class Target:
    """The frozen VLA and how an observation becomes its inputs."""

    model: nn.Module
    inputs: Callable[[ObservationSample], PolicyInputs]
    name: str
    backbone: str
    views: int
    dim: int
    grid: tuple[int, int] = (16, 16)

    def estimator_config(self, **arch) -> EstimatorConfig:
        return EstimatorConfig(dim=self.dim, grid=self.grid, views=self.views, backbone=self.backbone, **arch)


# ---- targets ------------------------------------------------------------------------------
def load_target(name: str, seed: int = 0, device: str | torch.device = "cpu",
                config: LlamaConfig | None = None) -> Target:
    """A policy of ``jnd_patch.families.loading.load_policy`` (``tiny``, ``tiny-oft``, hub id or directory).

    Observations become model inputs through the policy's own ``model_inputs`` (processor,
    proprio normalisation), exactly as in its rollouts. ``config`` swaps a tiny model for one
    of another size (tests). A real OFT checkpoint trains through the policy's
    ``training_model`` (``jnd_patch.families.hub.OFTTrainingModel``: the VLA's ``.projector`` and a
    differentiable ``action_chunk``); the tiny models are their own training models.
    """
    policy = load_policy(name, device=device, seed=seed)
    model = policy.model if policy.training_model is None else policy.training_model
    if config is not None:
        if name not in TINY:
            raise JNDPatchError(f"config= only resizes the tiny models, not {name!r}")
        small = architectures.SmallOFT if policy.family == "oft" else architectures.SmallOpenVLA
        model = small(config=config, seed=seed)
    if policy.family == "oft" and not is_continuous(model):
        raise JNDPatchError(
            f"{name}: OFT training needs a differentiable action_chunk(input_ids, pixel_values, proprio); this "
            "jnd_patch.families.loading Policy exposes no training_model that has one"
        )

    def inputs(sample: ObservationSample) -> PolicyInputs:
        x = policy.model_inputs(list(sample.frames), sample.instruction, sample.proprio)
        return PolicyInputs(x["input_ids"], x["pixel_values"], x.get("proprio"))

    resolved = resolve_model(model, None)
    lay = resolved.layout
    return Target(model, inputs, name, lay.backbone, lay.views, resolved.decoder.config.hidden_size, lay.grid)


def prepare_vla(vla: nn.Module, device: torch.device) -> nn.Module:
    """Frozen, eval mode, bf16 on GPU and fp32 on CPU."""
    dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
    return vla.to(device=device, dtype=dtype).eval().requires_grad_(False)


def _to(inputs: PolicyInputs, vla: nn.Module) -> PolicyInputs:
    p = next(vla.parameters())
    return PolicyInputs(inputs.input_ids.to(p.device), inputs.pixel_values.to(p.device, p.dtype),
                        None if inputs.proprio is None else inputs.proprio.to(p.device, p.dtype))


# ---- checkpoint files ---------------------------------------------------------------------
def optimizer_path(checkpoint: str | os.PathLike) -> Path:
    p = Path(checkpoint)
    return p.with_name(p.name.removesuffix(".safetensors") + ".optim.safetensors")


# ---- training loop ------------------------------------------------------------------------
def _batches(data: Iterable[ObservationSample], size: int) -> Iterator[list[ObservationSample]]:
    it = iter(data)
    while True:
        batch = [s for _, s in zip(range(size), it, strict=False)]
        if len(batch) < size:
            raise JNDPatchError(
                f"the observation stream ran out after a partial batch ({len(batch)} < {size}); "
                "stream with loop=True or lower the steps"
            )
        yield batch


def _restore_rng(state: TrainingState | None, step: int, seed: int, acc, path: str | os.PathLike) -> None:
    """Every process's generators where the checkpoint's run left them (an older state file: a seed per step)."""
    if state is None or state.rng is None:
        seed_everything(seed + step)
        if acc.is_main_process:
            print(f"note: {path} holds no RNG state; the resumed run draws other noise than an uninterrupted one",
                  file=sys.stderr)
        return
    if state.step != step:
        raise JNDPatchError(f"{path} is the optimizer state of step {state.step}, the estimator is at step {step}")
    if len(state.rng) != acc.num_processes:
        raise JNDPatchError(f"{path} was saved by {len(state.rng)} process(es), this run has {acc.num_processes}")
    set_rng_state(state.rng[acc.process_index], acc.device)


def train(target: Target, data: Iterable[ObservationSample], estimator: JNDEstimator, config: TrainConfig, *,
          out: str | os.PathLike | None = None, start_step: int = 0, resume_state: str | os.PathLike | None = None,
          accelerator=None, provenance: dict | None = None, progress: bool = True,
          log_file: str | os.PathLike | None = None) -> list[dict]:
    """Run ``config.steps - start_step`` optimizer steps; returns the per-step log (main process).

    Only the estimator's parameters are optimised; ``target.model`` is frozen in place. Resuming:
    ``start_step`` is the checkpoint's step, ``resume_state`` its ``<name>.optim.safetensors`` (optimizer
    and RNG), and ``data`` continues after the ``start_step * batch_size`` observations already used.
    """
    acc = accelerator or make_accelerator(cpu=not torch.cuda.is_available())
    # one observation per forward, one optimizer step per batch; a caller's accelerator gets its
    # setting back, and its call count restarts so batch boundaries line up even after another run
    caller_steps = acc.gradient_accumulation_steps
    acc.gradient_accumulation_steps, acc.step = config.batch_size, 0
    seed_everything(config.seed)
    vla = prepare_vla(target.model, acc.device)
    estimator = estimator.to(acc.device, torch.float32).train()
    estimator.zero_grad(set_to_none=True)  # nothing left over from an interrupted run
    bare = estimator
    opt = torch.optim.AdamW(estimator.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    if resume_state is not None:
        _restore_rng(load_training_state(resume_state, opt), start_step, config.seed, acc, resume_state)
    wrapped, opt = acc.prepare(estimator, opt)
    history: list[dict] = []
    log = open(log_file, "a") if (log_file and acc.is_main_process) else None  # noqa: SIM115
    from tqdm.auto import tqdm

    bar = tqdm(total=config.steps, initial=start_step, disable=not (progress and acc.is_main_process),
               desc="train estimator", dynamic_ncols=True)
    batches = _batches(data, config.batch_size)
    try:
        for step in range(start_step + 1, config.steps + 1):
            t0 = time.perf_counter()
            sums: dict[str, float] = {}
            for sample in next(batches):
                with acc.accumulate(wrapped):  # gradients sync, and the optimizer steps, on the batch's last one
                    terms = jnd_loss(vla, wrapped, _to(target.inputs(sample), vla), config.objective,
                                     config.views, config_of=bare)
                    acc.backward(terms.loss)  # accelerate divides by gradient_accumulation_steps
                    if acc.sync_gradients and config.grad_clip > 0:
                        acc.clip_grad_norm_(wrapped.parameters(), config.grad_clip)
                    opt.step()
                    opt.zero_grad(set_to_none=True)
                row = {"loss": float(terms.loss.detach()), "d_act": sum(terms.d_act.values()),
                       "M": sum(terms.magnitude.values()) / len(terms.magnitude),
                       "score_abs": terms.score_abs, "score_rel": terms.score_rel}
                for v in terms.d_act:
                    row[f"d_act_view{v}"], row[f"M_view{v}"] = terms.d_act[v], terms.magnitude[v]
                for k, v in row.items():
                    sums[k] = sums.get(k, 0.0) + v / config.batch_size
            keys = sorted(sums)
            means = acc.reduce(torch.tensor([sums[k] for k in keys], device=acc.device), reduction="mean")
            entry = {"step": step, **{k: float(v) for k, v in zip(keys, means.tolist(), strict=True)},
                     "sec": time.perf_counter() - t0}
            if acc.is_main_process:
                history.append(entry)
                if log is not None:
                    log.write(json.dumps(entry) + "\n")
                    log.flush()
                if step % config.log_every == 0 or step == config.steps:
                    bar.set_postfix(loss=f"{entry['loss']:.4f}", d_act=f"{entry['d_act']:.4f}",
                                    M=f"{entry['M']:.3f}", abs=f"{entry['score_abs']:.3f}",
                                    rel=f"{entry['score_rel']:.3f}")
            bar.update(1)
            if out is not None and (step == config.steps or (config.save_every and step % config.save_every == 0)):
                rng = gather_rng(acc)  # every process's generators after this step (waits for all of them)
                if acc.is_main_process:
                    save_checkpoint(acc.unwrap_model(wrapped), opt, out, step, config, provenance or {},
                                    world_size=acc.num_processes, rng=rng)
    finally:
        bar.close()
        if log is not None:
            log.close()
        bare.zero_grad(set_to_none=True)
        acc.gradient_accumulation_steps = caller_steps
    bare.eval()
    return history


def save_checkpoint(estimator: JNDEstimator, opt: torch.optim.Optimizer, out: str | os.PathLike, step: int,
                    config: TrainConfig, provenance: dict, world_size: int = 1,
                    rng: list[dict] | None = None) -> None:
    """Estimator file (training provenance in its config) + optimizer / RNG state beside it, replaced together."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    training = {
        **provenance,
        "objective": config.objective.to_dict(),
        "views_trained": list(config.views) if config.views is not None else list(range(estimator.config.views)),
        "step": step, "steps": config.steps, "batch_size": config.batch_size, "world_size": world_size,
        "lr": config.lr, "weight_decay": config.weight_decay, "grad_clip": config.grad_clip, "seed": config.seed,
    }
    stored = dataclasses.replace(estimator.config, training=training)  # the estimator itself is left as it is
    state = optimizer_path(out)
    save_estimator(estimator, staged(out), config=stored)
    save_training_state(staged(state), opt, TrainingState(step, rng))
    commit({out: staged(out), state: staged(state)}, journal_of(out))


# ---- CLI ----------------------------------------------------------------------------------
ARCHITECTURE = ("reduction", "n_spatial", "n_mixing", "bound")  # EstimatorConfig fields a new run sets by flag
RESUMED = ("steps", "batch_size", "lr", "weight_decay", "grad_clip", "seed")  # kept from the checkpoint unless given


def _parser() -> argparse.ArgumentParser:
    """Run flags here; optimisation, objective and architecture flags come from their dataclasses.

    Those default to None, so a flag given can be told from one left out: a new run takes the
    dataclass defaults (the paper's objective), a resumed one the checkpoint's values.
    """
    p = argparse.ArgumentParser(prog="python -m jnd_patch.training.train", description=__doc__.split("\n")[0])
    p.add_argument("--model", required=True, help="tiny, tiny-oft, or a hub id / local path (see jnd_patch.families)")
    p.add_argument("--data", required=True, nargs="+", help="observation shard directories or files")
    p.add_argument("--out", required=True, help="estimator checkpoint to write (.safetensors)")
    p.add_argument("--resume", nargs="?", const=True, metavar="CHECKPOINT",
                   help="continue from CHECKPOINT (its optimizer state beside it); bare: from --out if it is there, "
                        "else start a new run")
    add_arguments(p, TrainConfig, unset=True)
    add_arguments(p.add_argument_group("objective"), Objective, unset=True)
    add_arguments(p.add_argument_group("architecture (new runs)"), EstimatorConfig, only=ARCHITECTURE, unset=True)
    p.add_argument("--log-file", help="append one JSON line per step")
    p.add_argument("--cpu", action="store_true", help="train on CPU even if a GPU is present")
    p.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on a shared CPU)")
    p.add_argument("--no-progress", action="store_true")
    return p


def _objective(args: argparse.Namespace, target: Target, previous: dict | None) -> Objective:
    """Flags given override the checkpoint's objective (on resume) or the paper's defaults."""
    mag = (3e-4, 5e-4)[: target.views] if is_continuous(target.model) else (0.01,)
    base = dict(previous) if previous else {"lambda_mag": mag}
    base.update(given(Objective, args))
    base["lambda_mag"] = tuple(base["lambda_mag"])
    return Objective(**base)


def _checkpoint(args: argparse.Namespace, acc) -> Path | None:
    """The checkpoint to continue from (None: a new run), after finishing any save a kill interrupted."""
    paths = [Path(args.out)] + ([Path(args.resume)] if isinstance(args.resume, str) else [])
    if acc.is_main_process:
        for p in paths:
            recover(journal_of(p), [staged(p), staged(optimizer_path(p))])
    acc.wait_for_everyone()
    if not args.resume:
        return None
    if args.resume is True and not paths[0].exists():
        if acc.is_main_process:
            print(f"note: no checkpoint at {paths[0]} yet; starting a new run", file=sys.stderr)
        return None
    return paths[-1]


def _data_identity(source: Sequence[str], described: Mapping) -> str:
    """The shards by name, size, header (shapes, instructions, description) and a sample of their bytes."""
    parts: list[bytes | str] = []
    for p in list_shards(source):
        size = p.stat().st_size
        with open(p, "rb") as f:
            header = f.read(8 + int.from_bytes(f.read(8), "little"))
            f.seek(size // 2)
            parts += [f"{p.name}:{size}", header, f.read(4096)]
    return f"{described['shards']} shard(s), {described['observations']} observations (sha {digest(*parts)})"


def _layout(of: Target | EstimatorConfig) -> str:
    return f"{of.backbone}, {of.views} view(s), {of.grid[0]}x{of.grid[1]} grid, dim {of.dim}"


def _arch_of(config: EstimatorConfig) -> dict:
    return {k: getattr(config, k) for k in ARCHITECTURE}


def _architecture(values: Mapping) -> str:
    return ", ".join(f"{k} {values[k]}" for k in ARCHITECTURE)


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    torch.set_num_threads(args.threads)
    acc = make_accelerator(cpu=args.cpu or not torch.cuda.is_available())
    source = _checkpoint(args, acc)
    previous = load_estimator(source) if source is not None else None
    training = dict(previous.config.training) if previous is not None else {}
    values = {k: training[k] for k in RESUMED if k in training}
    if "views_trained" in training:
        values["views"] = tuple(training["views_trained"])
    values.update(given(TrainConfig, args))
    seed = values.get("seed", TrainConfig.seed)
    target = load_target(args.model, seed=seed, device=acc.device)
    arch = given(EstimatorConfig, args, only=ARCHITECTURE)
    if previous is None:
        seed_everything(seed)  # a reproducible initialisation, whatever loading the target drew
        estimator = JNDEstimator(target.estimator_config(**arch))
    else:
        estimator = previous
    config = TrainConfig(**values, objective=_objective(args, target, training.get("objective")))
    described = describe_shards(args.data)
    identity = {"data": _data_identity(args.data, described), "layout": _layout(target),
                "architecture": _architecture({**_arch_of(estimator.config), **arch}),
                "model": f"weights sha {weights_digest(target.model)}",
                "run": f"seed {config.seed}, {config.batch_size} observation(s) per process x "
                       f"{acc.num_processes} process(es)"}
    start, state = 0, None
    if previous is not None:
        # layout and architecture from the estimator itself, so checkpoints older than "identity" are checked too
        check_resume({"layout": _layout(previous.config), "architecture": _architecture(_arch_of(previous.config)),
                      **training.get("identity", {})}, identity, source)
        start = int(training.get("step", 0))
        if start >= config.steps:
            raise JNDPatchError(f"{source} is already at step {start}; pass --steps > {start} to continue")
        state = optimizer_path(source)
        if not state.is_file():
            state = None
            if acc.is_main_process:
                print(f"note: no optimizer state at {optimizer_path(source)}; resuming with a fresh AdamW state",
                      file=sys.stderr)
    stream = ShardDataset(args.data, shuffle=True, seed=config.seed, loop=True, rank=acc.process_index,
                          world_size=acc.num_processes)
    data = itertools.islice(stream, start * config.batch_size, None)  # where the checkpoint's steps left it
    provenance = {"model": args.model, "data": described, "identity": identity,
                  "resumed_from": os.fspath(source) if source is not None else None}
    hist = train(target, data, estimator, config, out=args.out, start_step=start, resume_state=state,
                 accelerator=acc, provenance=provenance, progress=not args.no_progress, log_file=args.log_file)
    if acc.is_main_process and hist:
        last = hist[-1]
        print(f"saved {args.out} at step {last['step']}: loss {last['loss']:.4f}, D_act {last['d_act']:.4f}, "
              f"M {last['M']:.3f}")
    acc.end_training()  # destroys the process group: gloo's threads alive at exit abort a rank ("terminate called")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())


__all__ = ["Target", "TrainConfig", "load_target", "main", "optimizer_path", "save_checkpoint", "train"]
