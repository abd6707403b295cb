"""How good, and how vision-dependent, is a trained policy? Held-out accuracy and perturbation tables.

On frames of demonstrations the policy never trained on (its provenance names them), next to the
random stand-in of the same layout:

* held-out fidelity to the expert: OpenVLA layout: exact action-token accuracy, within +-5 bins,
  gripper; OFT layout: L1 of the normalised chunk, of its first action, gripper agreement;
* vision dependence: how far the action moves when the frame is swapped for another held-out
  frame, when half (or 90 %) of the projected visual tokens are zeroed, and when the instruction
  is swapped: OpenVLA layout: KL over the 256 action bins at the same 7 positions (teacher
  forced on the unperturbed greedy tokens); OFT layout: L1 between normalised chunks.

    python benchmarks/bench_policy.py --policy checkpoints/bc-oft-object --demos DEMO_DIR --frames 64 \
        --markdown docs/results/policy-oft.md

Prints markdown tables; ``--json`` writes the numbers too.
"""

from __future__ import annotations

import argparse
import json
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from results_page import add_markdown_argument, recorded

from jnd_patch.families.interface import toy_prompt_ids
from jnd_patch.families.loading import load_policy
from jnd_patch.families.openvla import (
    ACTION_DIM,
    ACTION_TOKEN_END,
    ACTION_TOKEN_START,
    EMPTY_TOKEN,
    frames_to_pixel_values,
    images_to_frames,
)
from jnd_patch.training.policy_data import build_cache, center_cropped

BINS = slice(ACTION_TOKEN_START, ACTION_TOKEN_END)  # OpenVLA's action-token ids


@contextmanager
def zeroed_tokens(model: torch.nn.Module, fraction: float, seed: int):
    """Zero a random ``fraction`` of the projected visual tokens (a projector forward hook)."""
    g = torch.Generator().manual_seed(seed)

    def hook(_module, _inputs, out: torch.Tensor) -> torch.Tensor:
        keep = (torch.rand(out.shape[1], generator=g) >= fraction).to(out.dtype)
        return out * keep[None, :, None].to(out.device)

    handle = model.projector.register_forward_hook(hook)
    try:
        yield
    finally:
        handle.remove()


def _ids(instruction: str) -> torch.Tensor:
    return torch.tensor([toy_prompt_ids(instruction) + [EMPTY_TOKEN]])


@torch.no_grad()
def bin_logprobs(model, instruction: str, pixel_values: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
    """(7, 256) log-probabilities over the action bins at the positions that predict ``tokens``."""
    ids = torch.cat([_ids(instruction), tokens[None]], dim=1)
    hidden = model.language_model.model(inputs_embeds=model.embed(ids, pixel_values), use_cache=False)
    logits = model.language_model.lm_head(hidden.last_hidden_state[:, -ACTION_DIM - 1 : -1])[0]
    return F.log_softmax(logits[:, BINS].float(), dim=-1)


@torch.no_grad()
def chunk(model, instruction: str, pixel_values: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
    return model.action_chunk(_ids(instruction)[:, :-1], pixel_values, proprio)[0].float()


def _pixel_values(frames_u8: np.ndarray) -> torch.Tensor:
    return frames_to_pixel_values(images_to_frames(list(frames_u8)))


def _response(model, oft: bool, text: str, pv: torch.Tensor, prop: torch.Tensor | None,
              tokens: torch.Tensor | None) -> torch.Tensor:
    """What the distance is taken on: the normalised chunk (OFT) or the bins' log-probabilities."""
    return chunk(model, text, pv, prop) if oft else bin_logprobs(model, text, pv, tokens)


def _distance(oft: bool, a: torch.Tensor, base: torch.Tensor) -> float:
    if oft:
        return float((a - base).abs().mean())
    return float(F.kl_div(a, base, log_target=True, reduction="none").sum(-1).mean())


def vision_dependence(policy, cache, rows: np.ndarray, other_instruction: str, seed: int = 0) -> dict[str, list]:
    """Per-frame action change under each perturbation (KL over bins, or chunk L1)."""
    model, oft = policy.model, policy.family == "oft"
    views = policy.views
    swap = np.random.default_rng(seed).permutation(rows)
    out: dict[str, list] = {"swapped frame": [], "50% tokens zeroed": [], "90% tokens zeroed": [],
                            "instruction swapped": []}
    for i, r in enumerate(rows):
        text = cache.instructions[cache.episode[r]]
        pv = _pixel_values(center_cropped(cache.frames[r][:views]))
        pv_other = _pixel_values(center_cropped(cache.frames[swap[i]][:views]))
        prop, tokens = None, None
        if oft:
            norm = getattr(model, "normalised_proprio", None)  # the random stand-in takes proprio as given
            prop = norm(cache.proprio[r])[None] if norm else torch.zeros(1, 8)
        else:
            tokens, _ = model.predict_action_tokens(_ids(text)[:, :-1], pv)
        base = _response(model, oft, text, pv, prop, tokens)
        out["swapped frame"].append(_distance(oft, _response(model, oft, text, pv_other, prop, tokens), base))
        for frac, key in ((0.5, "50% tokens zeroed"), (0.9, "90% tokens zeroed")):
            with zeroed_tokens(model, frac, seed + i):
                out[key].append(_distance(oft, _response(model, oft, text, pv, prop, tokens), base))
        swapped = _response(model, oft, other_instruction, pv, prop, tokens)
        out["instruction swapped"].append(_distance(oft, swapped, base))
    return out


def _fmt(values: list[float]) -> str:
    a = np.asarray(values, dtype=np.float64)
    return f"{a.mean():.4f} +- {a.std():.4f}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--policy", required=True, help="a checkpoint directory written by jnd_patch.training.policy_train")
    p.add_argument("--demos", required=True, help="the demonstration directory it was trained on")
    p.add_argument("--cache", default=None, help="frame cache (default: DEMOS/.bc-cache)")
    p.add_argument("--frames", type=int, default=64, help="held-out frames for the perturbation table")
    p.add_argument("--other-instruction", default="put the bowl on the plate")
    p.add_argument("--json", default=None)
    add_markdown_argument(p)
    args = p.parse_args(argv)
    with recorded(args.markdown, f"Held-out fidelity and vision dependence: {Path(args.policy).name}", __file__,
                  argv):
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    policy = load_policy(args.policy)
    prov = policy.model.provenance
    cache = build_cache(args.demos, args.cache or Path(args.demos) / ".bc-cache", views=2, progress=False)
    held = np.asarray(prov["data"]["heldout_episodes"])
    rows = cache.episode_rows(held)
    pick = np.random.default_rng(0).permutation(rows)[: args.frames]
    final = prov.get("final", {})
    print(f"### {args.policy} ({policy.family} layout): {len(held)} held-out demos, {len(rows)} frames; "
          f"trained {prov['step']} steps on {len(prov['data']['train_episodes'])} demos\n")
    print("| split | " + " | ".join(final.get("heldout", {})) + " |")
    print("|---|" + "---|" * len(final.get("heldout", {})))
    for split in ("train", "heldout"):
        if split in final:
            print(f"| {split} | " + " | ".join(f"{v:.4f}" for v in final[split].values()) + " |")
    stand_in = load_policy("tiny-oft" if policy.family == "oft" else "tiny")
    measure = "chunk L1 (normalised)" if policy.family == "oft" else "KL over the 256 bins"
    results = {"policy": vision_dependence(policy, cache, pick, args.other_instruction),
               "random stand-in": vision_dependence(stand_in, cache, pick, args.other_instruction)}
    keys = list(results["policy"])
    print(f"\nVision dependence on {len(pick)} held-out frames: {measure}, mean +- sd\n")
    print("| model | " + " | ".join(keys) + " |")
    print("|---|" + "---|" * len(keys))
    for name, res in results.items():
        print(f"| {name} | " + " | ".join(_fmt(res[k]) for k in keys) + " |")
    print(f"\n({time.perf_counter() - t0:.0f} s)")
    if args.json:
        Path(args.json).write_text(json.dumps({"final": final, "vision": results}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
