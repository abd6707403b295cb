"""Main job on the embedded default: stale-KV reuse on a tiny OpenVLA-shaped model, on CPU.

The model and the estimator are randomly initialised, so the actions mean nothing; the
point is the pipeline: one-line apply, unchanged predict_action calls, what the patch did
at every control step, agreement with the unpatched model, and the compute it saved.

    python examples/demo.py [--policy strict_guarded] [--ratio 0.6] [--ranker jnd] [--steps 8]
"""

from __future__ import annotations

import argparse
import time

import jnd_patch
from jnd_patch.tiny import TinyOpenVLA, moving_object_frames, prompt_ids


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", default="strict_guarded", choices=["soft", "strict_guarded"])
    ap.add_argument("--ratio", type=float, default=0.6)
    ap.add_argument("--ranker", default="jnd", choices=["jnd", "random", "vla_cache"])
    ap.add_argument("--steps", type=int, default=8)
    args = ap.parse_args()

    vla = TinyOpenVLA(seed=0)
    estimator = jnd_patch.JNDEstimator(jnd_patch.EstimatorConfig(dim=vla.config.hidden_size, reduction=8))
    ids = prompt_ids(20)
    frames = moving_object_frames(args.steps)
    print("tiny random OpenVLA-shaped model (12 layers, 256 visual tokens): its actions mean nothing\n")

    t0 = time.perf_counter()
    reference = [vla.predict_action_tokens(ids, pv)[0] for pv in frames]
    t_vanilla = time.perf_counter() - t0

    handle = jnd_patch.apply(vla, estimator, policy=args.policy, ratio=args.ratio, ranker=args.ranker)
    handle.reset()  # a new episode
    print("| step | reused per controlled layer | candidates | fallback | rel. FLOPs | action tokens = unpatched |")
    print("|---|---|---|---|---|---|")
    agree, rel = 0, []
    t0 = time.perf_counter()
    for pv, ref in zip(frames, reference, strict=True):
        tokens, _ = vla.predict_action_tokens(ids, pv)  # what predict_action decodes; call unchanged
        s = handle.last_step
        same = int((tokens == ref).sum())
        agree += same
        rel.append(s.relative_flops)
        print(f"| {s.step} | {s.reused} | {s.candidates} | {s.fallback} | {s.relative_flops:.3f} | {same}/7 |")
    t_patched = time.perf_counter() - t0
    handle.remove()
    print(f"\naction-token agreement {agree}/{7 * len(frames)}; mean relative prefill FLOPs "
          f"{sum(rel) / len(rel):.3f}; wall clock {t_vanilla:.2f}s vanilla vs {t_patched:.2f}s patched "
          f"for {args.steps} steps (tiny model: timing is dominated by overheads, see benchmarks/)")


if __name__ == "__main__":
    main()
