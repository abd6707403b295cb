"""Time and memory of vanilla, KV reuse 0.8 and pruning 0.875 against visual tokens and depth.

OpenVLA layout (causal prefill + 6 decode steps) with 1, 2 or 4 images (256, 512, 1024 visual
tokens; 512 is OFT's two views) at ``--layers``, then ``--depths`` at one image. Each model
is timed as ``bench_speed`` does (settings interleaved, oracle per setting). The stale-K/V
store is measured: bytes of the storages it keeps alive after the prefill, next to
(2 x layers x kv width + hidden) x prefill tokens x bytes for the layers it holds (full-length K/V
per layer and the last layer's output).

    python benchmarks/bench_scaling.py [--hidden 512] [--views 1 2 4] [--depths 8 16 32] [--repeats 3]
        [--markdown docs/results/scaling.md]
"""

from __future__ import annotations

import argparse
from typing import Any

import torch
import transformers
from allocator import MODES, setup
from bench_speed import cpu_name
from results_page import add_markdown_argument, recorded
from speed_measure import Runner, expected_store_bytes, parse_settings
from speed_models import ModelSize, build_bench

SETTINGS = ["strict_guarded:0.8", "budgeted:0.875"]


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--hidden", type=int, default=512)
    ap.add_argument("--layers", type=int, default=32, help="depth of the visual-token sweep")
    ap.add_argument("--views", type=int, nargs="+", default=[1, 2, 4], help="images of 256 visual tokens")
    ap.add_argument("--depths", type=int, nargs="+", default=[8, 16, 32], help="depths at one image")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--settings", nargs="+", default=SETTINGS)
    ap.add_argument("--ranker", default="jnd")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--allocator", choices=MODES, default="pinned",
                    help="CPU: glibc's malloc thresholds fixed (default) or as configured (see allocator.py)")
    add_markdown_argument(ap)
    return ap.parse_args(argv)


def configs(args: argparse.Namespace) -> list[tuple[int, int]]:
    """(views, layers) pairs: the visual-token sweep, then the depth sweep (without repeating one)."""
    out = [(v, args.layers) for v in args.views]
    return out + [(1, d) for d in args.depths if (1, d) not in out]


def run_config(views: int, layers: int, args: argparse.Namespace) -> list[dict[str, Any]]:
    """One model: every setting timed; one summary row per setting."""
    bench = build_bench("openvla", ModelSize(layers, args.hidden), views=views,
                        steps=args.warmup + args.repeats + 1, device=args.device)
    with torch.no_grad():
        bench.action(bench.frames[0])
    results = Runner.create(bench).run(parse_settings(args.settings, [args.ranker]), args.repeats, args.warmup)
    seq = int(bench.embeds(bench.frames[0]).shape[1])
    rows = []
    for name, m in results.items():
        held = int(m.get("store_layers", 0))
        rows.append({"visual": 256 * views, "layers": layers, "seq": seq, "setting": name, **m,
                     "expected": expected_store_bytes(bench, held, torch.float32, seq) if held else 0})
    return rows


def table(rows: list[dict[str, Any]]) -> str:
    lines = ["| visual tokens | layers | prefill tokens | setting | rel. FLOPs | decoder prefill ms | / vanilla "
             "| efficiency (oracle / patched) | efficiency (oracle + stale keys / patched) | per-action ms | / vanilla "
             "| decode ms (6 steps) | decode / vanilla's | K/V store MB measured / expected (layers) | KV cache MB |",
             "|---" * 15 + "|"]
    for r in rows:
        lines.append(f"| {r['visual']} | {r['layers']} | {r['seq']} | {r['setting']} | {r['rel_flops']:.3f} "
                     f"| {1e3 * r['decoder']:.1f} | {r['prefill_ratio']:.3f} | {r['efficiency']:.3f} "
                     f"| {r['efficiency_keys']:.3f} "
                     f"| {1e3 * r['action']:.1f} | {r['action_ratio']:.3f} "
                     f"| {1e3 * r['decode']:.1f} | {r['decode_ratio']:.3f} "
                     f"| {r['store'] / 2**20:.2f} / {r['expected'] / 2**20:.2f} ({int(r.get('store_layers', 0))}) "
                     f"| {r['cache'] / 2**20:.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    allocator = setup(args.allocator) if args.device == "cpu" else "CUDA caching allocator"
    rows = [r for views, layers in configs(args) for r in run_config(views, layers, args)]
    where = cpu_name() if args.device == "cpu" else torch.cuda.get_device_name(torch.device(args.device))
    with recorded(args.markdown, "Scaling: time and memory against visual tokens and depth", __file__, argv):
        print(f"OpenVLA-layout random models, hidden {args.hidden}, float32, {where}, "
              f"{torch.get_num_threads()} thread(s); transformers {transformers.__version__}, "
              f"torch {torch.__version__}; median of {args.repeats} steps after {args.warmup} warm-up, "
              f"settings interleaved per model; {allocator}\n")
        print(table(rows))
    return rows


if __name__ == "__main__":
    main()
