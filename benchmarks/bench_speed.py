"""Speed of stale-KV reuse and budgeted pruning on an OpenVLA-shaped random model scaled to a CPU.

Same layout and token counts as OpenVLA (BOS + 256 visual + prompt, 7 action tokens,
32 layers, so the paper's layer indices apply unchanged), narrower (hidden 512). Prints,
side by side in one run (settings interleaved step by step): prefill time, per-action
time (prefill + 6 decode steps), the plugin's own per-step overhead (estimator +
selection) and the analytic relative FLOPs, one row per policy x ratio x ranker.

    python benchmarks/bench_speed.py [--hidden 512] [--repeats 5] [--ranker jnd random]
        [--settings strict_guarded:0.6 budgeted:0.75 ...]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

import jnd_patch
from jnd_patch.tiny import TinyOpenVLA, moving_object_frames, prompt_ids, tiny_llama_config


class DecoderClock:
    """Wall time of the first decoder-stack call (the prefill) after ``arm()``."""

    def __init__(self, decoder: torch.nn.Module) -> None:
        self.seconds, self._t0, self._armed = 0.0, 0.0, False
        decoder.register_forward_pre_hook(self._start)
        decoder.register_forward_hook(self._stop)

    def arm(self) -> None:
        self._armed = True

    def _start(self, *_):
        if self._armed:
            self._t0 = time.perf_counter()

    def _stop(self, *_):
        if self._armed:
            self.seconds, self._armed = time.perf_counter() - self._t0, False


def control_step(vla, ids, prev, pv, clock, handle) -> dict[str, float]:
    """One measured control step on ``pv`` after a history step on ``prev``."""
    out = {}
    plan_time = 0.0
    if handle is not None:
        original = handle._plan_step

        def traced(*a, **k):
            nonlocal plan_time
            t0 = time.perf_counter()
            res = original(*a, **k)
            plan_time += time.perf_counter() - t0
            return res

        handle._plan_step = traced
        handle.reset()
        vla(ids, pixel_values=prev)
    clock.arm()
    t0 = time.perf_counter()
    vla(ids, pixel_values=pv)
    out["prefill"], out["decoder"] = time.perf_counter() - t0, clock.seconds
    out["overhead"] = plan_time
    out["rel_flops"] = handle.last_step.relative_flops if handle is not None else 1.0
    if handle is not None:
        handle.reset()
        vla(ids, pixel_values=prev)
    t0 = time.perf_counter()
    vla.predict_action_tokens(ids, pv)
    out["action"] = time.perf_counter() - t0
    if handle is not None:
        del handle._plan_step
    return out


Setting = tuple[str, str | None, float, str]  # name, policy (None = vanilla), ratio, ranker
DEFAULT_SETTINGS = ["strict_guarded:0.3", "strict_guarded:0.6", "strict_guarded:0.8", "budgeted:0.25",
                    "budgeted:0.5", "budgeted:0.75", "budgeted:0.875"]


def parse_settings(specs: list[str], rankers: list[str]) -> list[Setting]:
    out: list[Setting] = [("vanilla", None, 0.0, "-")]
    for spec in specs:
        policy, _, ratio = spec.partition(":")
        for ranker in rankers:
            out.append((f"{policy} {float(ratio):g} {ranker}", policy, float(ratio), ranker))
    return out


def measure_all(vla, est, ids, frames, settings: list[Setting]) -> dict[str, dict[str, float]]:
    """Settings interleaved within each step so drift hits all of them alike; medians."""
    clock = DecoderClock(vla.language_model.model)
    samples: dict[str, list[dict[str, float]]] = {s[0]: [] for s in settings}
    with torch.no_grad():
        for i in range(1, len(frames)):
            for name, policy, ratio, ranker in settings:
                if policy is None:
                    samples[name].append(control_step(vla, ids, frames[i - 1], frames[i], clock, None))
                    continue
                with jnd_patch.apply(vla, est, policy=policy, ratio=ratio, ranker=ranker) as handle:
                    samples[name].append(control_step(vla, ids, frames[i - 1], frames[i], clock, handle))
    return {name: {k: statistics.median(s[k] for s in rows) for k in rows[0]} for name, rows in samples.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--hidden", type=int, default=512)
    ap.add_argument("--layers", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=5, help="control steps measured per setting")
    ap.add_argument("--settings", nargs="+", default=DEFAULT_SETTINGS, help="policy:ratio pairs")
    ap.add_argument("--ranker", nargs="+", default=["jnd"], help="one row per ranker for every setting")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = tiny_llama_config(layers=args.layers, hidden=args.hidden, heads=args.hidden // 64,
                            kv_heads=args.hidden // 64, intermediate=int(args.hidden * 2.6875))
    vla = TinyOpenVLA(cfg, vision_dim=128)
    est = jnd_patch.JNDEstimator(jnd_patch.EstimatorConfig(dim=args.hidden, reduction=16)).eval()
    ids = prompt_ids(24)  # + empty token -> 282-token prefill, as a LIBERO prompt
    frames = moving_object_frames(args.repeats + 1)
    with torch.no_grad():  # warm-up
        vla.predict_action_tokens(ids, frames[0])
    results = measure_all(vla, est, ids, frames, parse_settings(args.settings, args.ranker))
    base = results["vanilla"]
    print(f"OpenVLA-shaped random model: {args.layers} layers, hidden {args.hidden}, 282-token prefill, "
          f"{torch.get_num_threads()} CPU threads, median of {args.repeats} steps (wall clock)\n")
    print("| policy ratio ranker | rel. FLOPs (decoder) | decoder prefill ms | / vanilla | full prefill ms | / vanilla "
          "| per-action ms | / vanilla | plugin overhead ms (% of vanilla action) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, m in results.items():
        print(f"| {name} | {m['rel_flops']:.3f} | {1e3 * m['decoder']:.1f} | {m['decoder'] / base['decoder']:.3f} "
              f"| {1e3 * m['prefill']:.1f} | {m['prefill'] / base['prefill']:.3f} "
              f"| {1e3 * m['action']:.1f} | {m['action'] / base['action']:.3f} "
              f"| {1e3 * m['overhead']:.2f} ({100 * m['overhead'] / base['action']:.1f}%) |")


if __name__ == "__main__":
    main()
