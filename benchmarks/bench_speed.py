"""Speed of stale-KV reuse and budgeted pruning against vanilla and against a lower bound (the oracle).

Random-weight OpenVLA-shaped (``--family openvla``: BOS + 256 visual + prompt, 282-token
prefill, then 6 one-token decode steps) or OpenVLA-OFT-shaped (``--family oft``: 512 visual +
proprio + prompt + 56 action slots, one bidirectional pass) models with the real models'
token counts and 32 layers (the paper's layer indices apply unchanged). All settings are
interleaved step by step in one run; medians over ``--repeats`` steps after ``--warmup``. On
a CPU a vanilla step also runs right before every setting's step, and the ratios to vanilla
are medians of those paired ratios (a shared CPU drifts within one round of settings).

For every setting: relative FLOPs (VLA-Cache's formula), decoder prefill time, the *oracle*
(the plain layer math on exactly the rows the patch computed at each layer, see
``speed_measure``), plugin efficiency ``oracle / patched`` and the plugin's whole cost
``patched - oracle``; for KV reuse also the oracle that attends to the reused keys too
(what reuse cannot avoid) and the plugin's code cost against it, per prefill and per action
(with the decode steps); per-action time and control frequency (OFT: 8 actions per call),
and the memory of the stale-K/V store
(measured: bytes of the storages it keeps alive) against (2 x layers x kv width + hidden) x
prefill tokens x bytes. ``--profile`` adds the ``torch.profiler`` breakdown of the plugin's cost by part.

    python benchmarks/bench_speed.py [--hidden 1024] [--repeats 5] [--ranker jnd fastv]
        [--settings strict_guarded:0.6 budgeted:0.75 ...] [--family openvla oft] [--profile]
    python benchmarks/bench_speed.py --device cuda --full-size     # Llama-2-7B shape, bf16, GPU

``--markdown PATH`` also writes the printed tables as a results page (docs/results/speed.md).

``--full-size``: 32 layers, hidden 4096, 32 heads, intermediate 11008, bf16, both families,
20 repeats after 3 warm-up steps, with the paper's GPU latencies printed for comparison.
Any of ``--hidden --layers --dtype --repeats`` still overrides it (CI runs it tiny on CPU).
"""

from __future__ import annotations

import argparse
import os
import platform
from typing import Any

import torch
import transformers
from allocator import MODES, setup
from results_page import add_markdown_argument, recorded
from speed_measure import Runner, Setting, expected_store_bytes, parse_settings
from speed_models import FAMILIES, LLAMA2_7B, Bench, ModelSize, build_bench
from speed_profile import profile_setting, profile_table

DEFAULT_SETTINGS = ["strict_guarded:0.3", "strict_guarded:0.6", "strict_guarded:0.8", "budgeted:0.25",
                    "budgeted:0.5", "budgeted:0.75", "budgeted:0.875"]
FULL_SIZE_SETTINGS = ["strict_guarded:0.6", "strict_guarded:0.8", "budgeted:0.75", "budgeted:0.875"]
OFT_ACTIONS_PER_CALL = 8  # one chunk of 8 actions per forward
# The paper's CUDA latency (ms) and relative FLOPs for the same settings, jnd ranker; the pruning
# table has its own vanilla row (52.88 ms), the reuse tables 46.07 (OpenVLA) and 137.43 (OFT).
PAPER = {
    ("openvla", "vanilla"): (46.07, 1.0, 46.07),
    ("openvla", "strict_guarded 0.8 jnd"): (34.79, 0.4044, 46.07),
    ("openvla", "budgeted 0.875 jnd"): (30.16, 0.3306, 52.88),
    ("oft", "vanilla"): (137.43, 1.0, 137.43),
    ("oft", "strict_guarded 0.8 jnd"): (91.05, 0.4945, 137.43),
}
DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--family", nargs="+", choices=FAMILIES, default=None, help="default openvla (full size: both)")
    ap.add_argument("--hidden", type=int, default=None, help="default 1024 (full size: 4096)")
    ap.add_argument("--layers", type=int, default=None, help="default 32")
    ap.add_argument("--views", type=int, default=1, help="OpenVLA family: images (256 visual tokens each)")
    ap.add_argument("--repeats", type=int, default=None, help="measured steps per setting; default 5 (full: 20)")
    ap.add_argument("--warmup", type=int, default=None, help="untimed steps first; default 1 (full size: 3)")
    ap.add_argument("--settings", nargs="+", default=None, help="policy:ratio pairs")
    ap.add_argument("--ranker", nargs="+", default=["jnd"], help="one row per ranker for every setting")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--allocator", choices=MODES, default="pinned",
                    help="CPU: glibc's malloc thresholds fixed (default) or as configured (see allocator.py)")
    ap.add_argument("--dtype", choices=DTYPES, default=None, help="default float32 (full size: bfloat16)")
    ap.add_argument("--full-size", action="store_true", help="Llama-2-7B-shaped decoder (see above)")
    ap.add_argument("--runs", type=int, default=1, help="whole runs per family (a fresh model each), then a "
                    "table of every run's decode / vanilla's")
    ap.add_argument("--profile", action="store_true", help="torch.profiler breakdown of the plugin's cost")
    ap.add_argument("--profile-repeats", type=int, default=1, help="profiled prefills per setting (medians)")
    add_markdown_argument(ap)
    args = ap.parse_args(argv)
    full = args.full_size
    defaults = {"family": list(FAMILIES) if full else ["openvla"], "repeats": 20 if full else 5,
                "warmup": 3 if full else 1, "dtype": "bfloat16" if full else "float32",
                "settings": FULL_SIZE_SETTINGS if full else DEFAULT_SETTINGS}
    for key, value in defaults.items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    return args


def model_size(args: argparse.Namespace) -> ModelSize:
    base = LLAMA2_7B if args.full_size else ModelSize(layers=32, hidden=1024)
    hidden, layers = args.hidden or base.hidden, args.layers or base.layers
    if hidden == base.hidden:
        return ModelSize(layers, hidden, base.head_dim, base.intermediate)
    return ModelSize(layers, hidden, base.head_dim if hidden >= base.head_dim else hidden)


def cpu_name() -> str:
    """The CPU's model name (Linux), else the platform's machine type."""
    try:
        with open("/proc/cpuinfo") as f:
            names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
    except OSError:
        names = []
    return f"{names[0] if names else platform.machine()} ({os.cpu_count()} cores)"


def describe(bench: Bench, args: argparse.Namespace, seq: int) -> str:
    s, dev = bench.size, torch.device(args.device)
    where = (torch.cuda.get_device_name(dev) if dev.type == "cuda"
             else f"{cpu_name()}, {torch.get_num_threads()} thread(s)")
    kind = "OpenVLA-OFT" if bench.family == "oft" else "OpenVLA"
    return (f"{kind}-shaped random model: {s.layers} layers, hidden {s.hidden}, {s.heads} heads, MLP {s.mlp}, "
            f"{256 * bench.views} visual tokens, {seq}-token prefill, {args.dtype}; {where}; transformers "
            f"{transformers.__version__}, torch {torch.__version__}; median of {args.repeats} steps after "
            f"{args.warmup} warm-up, all settings interleaved"
            + (f"; ratios to vanilla per step, against a vanilla step run right before each setting; "
               f"{args.allocator_text}" if dev.type == "cpu" else ""))


def _ms(x: float) -> str:
    return f"{1e3 * x:.1f}"


def profile_timing(results: dict[str, dict[str, Any]], names: list[str]) -> dict[str, tuple[float, float]]:
    """Setting -> (its timed prefill, its paired vanilla action), in ms as the tables print them
    (the results hold seconds)."""
    return {n: (1e3 * results[n]["decoder"], 1e3 * results[n]["van_action"]) for n in names}


def prefill_table(results: dict[str, dict[str, Any]]) -> str:
    """Ratios to vanilla are medians of per-step ratios to the vanilla run just before the setting."""
    lines = ["| setting | rel. FLOPs | decoder prefill ms | / vanilla | oracle ms | oracle / vanilla "
             "| efficiency (oracle / patched) | plugin cost ms (patched − oracle) | oracle + stale keys ms "
             "| its efficiency | plugin code cost ms (patched − it) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, m in results.items():
        lines.append(f"| {name} | {m['rel_flops']:.3f} | {_ms(m['decoder'])} | {m['prefill_ratio']:.3f} "
                     f"| {_ms(m['oracle'])} | {m['oracle_ratio']:.3f} | {m['efficiency']:.3f} "
                     f"| {_ms(m['cost_prefill'])} | {_ms(m['oracle_keys'])} | {m['efficiency_keys']:.3f} "
                     f"| {_ms(m['cost_code'])} |")
    return "\n".join(lines)


def action_table(results: dict[str, dict[str, Any]], bench: Bench, dtype: torch.dtype, seq: int) -> str:
    per_call = OFT_ACTIONS_PER_CALL if bench.family == "oft" else 1
    cuda = bench.device.type == "cuda"
    lines = ["| setting | per-action ms | / vanilla | control Hz | decode ms (6 steps) patched / oracle "
             "| decode / vanilla's | plugin code cost per action ms (% of vanilla action) "
             "| K/V store MB measured / expected (layers) | KV cache MB |" + (" step peak MB |" if cuda else ""),
             "|---|---|---|---|---|---|---|---|---|" + ("---|" if cuda else "")]
    for name, m in results.items():
        layers = int(m.get("store_layers", 0))
        expected = expected_store_bytes(bench, layers, dtype, seq) if layers else 0
        openvla = bench.family == "openvla"
        decode = f"{_ms(m['decode'])} / {_ms(m['oracle_decode'])} | {m['decode_ratio']:.3f}" if openvla else "- | -"
        peak = f" {m['peak'] / 2**20:.0f} |" if cuda else ""
        lines.append(f"| {name} | {_ms(m['action'])} | {m['action_ratio']:.3f} "
                     f"| {per_call / m['action']:.2f} | {decode} "
                     f"| {_ms(m['cost_action'])} ({100 * m['cost_action_share']:.1f}%) "
                     f"| {m['store'] / 2**20:.2f} / {expected / 2**20:.2f} ({layers}) "
                     f"| {m['cache'] / 2**20:.2f} |{peak}")
    return "\n".join(lines)


def paper_table(family: str, results: dict[str, dict[str, Any]]) -> str:
    """This run's per-action ratios next to the paper's GPU latencies for the same settings."""
    rows = [(name, PAPER[(family, name)]) for name in results if (family, name) in PAPER]
    if not rows:
        return ""
    lines = ["| setting | paper ms | paper / its vanilla | paper rel. FLOPs | this run per-action / vanilla |",
             "|---|---|---|---|---|"]
    for name, (ms, flops, vanilla) in rows:
        lines.append(f"| {name} | {ms:.2f} | {ms / vanilla:.3f} | {flops:.3f} | {results[name]['action_ratio']:.3f} |")
    return "\n".join(lines)


def runs_table(runs: list[dict[str, Any]]) -> str:
    """Per setting: each run's decode after the prefill / vanilla's decode (paired per step) and the worst."""
    names = list(runs[0]["results"])
    lines = ["| setting | " + " | ".join(f"run {i + 1}" for i in range(len(runs))) + " | worst |",
             "|---|" + "---|" * (len(runs) + 1)]
    for name in names:
        ratios = [run["results"][name]["decode_ratio"] for run in runs]
        lines.append(f"| {name} | " + " | ".join(f"{r:.3f}" for r in ratios) + f" | {max(ratios):.3f} |")
    return "\n".join(lines)


def run_family(family: str, args: argparse.Namespace) -> dict[str, Any]:
    """Build one model, time every setting, print the tables; returns the results."""
    dtype = DTYPES[args.dtype]
    steps = args.warmup + args.repeats + 1
    bench = build_bench(family, model_size(args), views=args.views, steps=steps, device=args.device, dtype=dtype)
    settings = parse_settings(args.settings, args.ranker)
    with torch.no_grad():  # warm-up of the vanilla path (allocator, kernels)
        bench.action(bench.frames[0])
    runner = Runner.create(bench)
    runner.paired_vanilla = bench.device.type == "cpu"  # a GPU to itself does not drift like a shared CPU
    results = runner.run(settings, args.repeats, warmup=args.warmup)
    seq = int(bench.embeds(bench.frames[0]).shape[1])
    print(describe(bench, args, seq) + "\n")
    print(prefill_table(results) + "\n")
    print(action_table(results, bench, dtype, seq) + "\n")
    paper = paper_table(family, results) if args.full_size else ""
    if paper:
        print("Paper (its GPU, real checkpoints, per action generation) against this run:\n\n" + paper + "\n")
    out: dict[str, Any] = {"results": results, "dtype": next(bench.model.parameters()).dtype}
    if args.profile:
        out["profiles"] = profiles = {
            s.name: profile_setting(bench, s, bench.frames[-2], bench.frames[-1], args.profile_repeats)
            for s in settings if s.policy
        }
        print(f"torch.profiler (CPU, with Python stacks), median of {args.profile_repeats} prefill(s) per setting "
              "on the last frame pair, patched (oracle):\n")
        timed = profile_timing(results, list(profiles))
        print(profile_table(profiles, "ms", timed) + "\n\n" + profile_table(profiles, "ops") + "\n")
    return out


def main(argv: list[str] | None = None) -> dict[str, dict[str, Any]]:
    """Runs every family in turn (one model alive at a time); returns each family's results."""
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    args.allocator_text = setup(args.allocator) if args.device == "cpu" else ""
    out = {}
    title = "Speed: reuse and pruning against vanilla and the oracle" + (" (full size)" if args.full_size else "")
    with recorded(args.markdown, title, __file__, argv):
        for family in args.family:
            runs = []
            for i in range(args.runs):
                if args.runs > 1:
                    print(f"## {family}: run {i + 1} of {args.runs}\n")
                runs.append(run_family(family, args))
                if torch.cuda.is_available():
                    torch.cuda.empty_cache()
            out[family] = runs[-1]
            if args.runs > 1 and family == "openvla":
                print(f"Decode (6 steps) after the prefill / vanilla's decode, median of the per-step ratios, "
                      f"each of {args.runs} runs:\n\n{runs_table(runs)}\n")
    return out


__all__ = ["main", "Setting"]

if __name__ == "__main__":
    main()
