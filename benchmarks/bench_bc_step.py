"""What a behaviour-cloning step costs per policy size: the budget that sets the suite policies' depth.

For each ``--sizes`` entry ``LAYERSxHIDDEN`` (heads = hidden / 32, one kv head per two heads, MLP
4 x hidden) and each family: parameters, the fp32 weights file's size, and the median time of
one training step (forward, loss, backward, AdamW) at ``--batch-size`` on random frames of the
real shapes (224 px, one view for OpenVLA, two plus proprio for OFT) with a libero_object
instruction, one torch thread. The data side (reading the cache, crops, jitter) is not in it;
``hours for N steps`` is the step time times ``--steps``.

    python benchmarks/bench_bc_step.py [--sizes 4x64 8x64 12x64 8x96 8x128] [--repeats 5]
        [--markdown docs/results/bc-step.md]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
import transformers
from bench_speed import cpu_name
from results_page import add_markdown_argument, recorded

from jnd_patch.families.interface import toy_prompt_ids
from jnd_patch.families.openvla import ACTION_DIM, EMPTY_TOKEN, NUM_ACTIONS_CHUNK
from jnd_patch.families.policies import FAMILIES
from jnd_patch.training.policy_train import loss_and_metrics

INSTRUCTION = "pick up the alphabet soup and place it in the basket"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", nargs="+", default=["4x64", "8x64", "12x64", "8x96", "8x128"], help="LAYERSxHIDDEN")
    ap.add_argument("--family", nargs="+", choices=sorted(FAMILIES), default=["oft", "openvla"])
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=5, help="timed steps after one warm-up step")
    ap.add_argument("--steps", type=int, default=6000, help="steps of the hours column")
    add_markdown_argument(ap)
    return ap.parse_args(argv)


def architecture(size: str) -> dict[str, int]:
    """``"8x96"`` -> the BC policy's architecture arguments."""
    try:
        layers, hidden = (int(x) for x in size.lower().split("x"))
    except ValueError:
        raise SystemExit(f"--sizes {size!r}: write LAYERSxHIDDEN, e.g. 8x96") from None
    if hidden % 32:
        raise SystemExit(f"--sizes {size!r}: hidden must be a multiple of 32 (heads of 32)")
    heads = hidden // 32
    return {"layers": layers, "hidden": hidden, "heads": heads, "kv_heads": max(1, heads // 2),
            "intermediate": 4 * hidden}


def inputs(family: str, model: torch.nn.Module, batch: int) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """One batch of random frames of the real shapes, and targets."""
    gen = torch.Generator().manual_seed(0)
    views = 2 if family == "oft" else 1
    ids = torch.tensor([toy_prompt_ids(INSTRUCTION) + [EMPTY_TOKEN]] * batch)
    out = {"input_ids": ids, "pixel_values": torch.randn(batch, 6 * views, 224, 224, generator=gen)}
    if family == "oft":
        out["proprio"] = torch.randn(batch, 8, generator=gen)
        return out, torch.rand(batch, NUM_ACTIONS_CHUNK, ACTION_DIM, generator=gen) * 2 - 1
    vocab = model.language_model.config.vocab_size
    return out, torch.randint(vocab - 256, vocab, (batch, ACTION_DIM), generator=gen)


def step_seconds(family: str, arch: dict[str, int], args: argparse.Namespace) -> tuple[int, float]:
    """(parameters, median seconds of one training step)."""
    model = FAMILIES[family](**arch)
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    batch, target = inputs(family, model, args.batch_size)
    times = []
    for i in range(args.repeats + 1):
        t0 = time.perf_counter()
        loss, _ = loss_and_metrics(model, family, batch, target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if i:
            times.append(time.perf_counter() - t0)
    params = sum(p.numel() for p in model.parameters())  # a tied embedding once
    return params, statistics.median(times)


def main(argv: list[str] | None = None) -> list[dict]:
    args = parse_args(argv)
    torch.set_num_threads(1)
    rows = []
    for size in args.sizes:
        arch = architecture(size)
        for family in args.family:
            params, seconds = step_seconds(family, arch, args)
            rows.append({"size": size, "family": family, "params": params, "seconds": seconds, **arch})
    with recorded(args.markdown, "Behaviour cloning: the cost of a training step per policy size", __file__, argv):
        print(f"Random frames of the real shapes, batch {args.batch_size}, one torch thread, {cpu_name()}; "
              f"transformers {transformers.__version__}, torch {torch.__version__}; median of {args.repeats} "
              "steps after one warm-up; the data side (cache reads, crops, jitter) not included\n")
        print(f"| layers x hidden | family | heads / kv heads | MLP | parameters (M) | fp32 file MB | step s "
              f"| hours for {args.steps} steps |\n|---|---|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['size']} | {r['family']} | {r['heads']} / {r['kv_heads']} | {r['intermediate']} "
                  f"| {r['params'] / 1e6:.2f} | {4 * r['params'] / 2**20:.1f} | {r['seconds']:.2f} "
                  f"| {r['seconds'] * args.steps / 3600:.1f} |")
    return rows


if __name__ == "__main__":
    main()
