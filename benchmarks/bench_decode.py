"""Why a decode after a KV-reuse prefill was sometimes 2.2-2.6x slower than vanilla's: page faults.

OpenVLA-layout random model (``--layers`` x ``--hidden``, float32, one torch thread), the 6
one-token decode steps of one control step timed in three ways, interleaved round by round:

- ``vanilla``: the stock model's prefill, then its decode steps;
- ``after reuse``: a KV-reuse prefill (``--policy``, ``--ratio``, after one history step), then
  the decode steps with the patch applied and its stale-K/V store alive (what ``bench_speed``
  times);
- ``after reuse, unpatched``: the same prefill's cache decoded by the stock model once the
  patch is removed and its store freed (the plugin out of the decode).

Per condition: wall, user and system time, the time off the CPU (wall - user - system: waiting
for a core another process holds) and minor page faults of the process during the decode
(``getrusage``), medians over ``--repeats`` rounds, and the ratio to the vanilla decode
of the same round. Each ``--allocator`` mode runs in a fresh process, so that no mode inherits
another's heap: ``default`` is glibc as configured, ``pinned`` fixes its mmap and trim
thresholds (``allocator.py``).

    python benchmarks/bench_decode.py [--views 1 4] [--repeats 7] [--markdown docs/results/decode.md]
"""

from __future__ import annotations

import argparse
import gc
import json
import resource
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
import transformers
from allocator import MODES, setup
from bench_speed import cpu_name
from results_page import add_markdown_argument, recorded
from speed_measure import decode_steps
from speed_models import ModelSize, build_bench

import jnd_patch

CONDITIONS = ("vanilla", "after reuse", "after reuse, unpatched")
FIELDS = ("wall", "user", "sys", "faults")
SHOWN = (*FIELDS, "off_cpu")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--hidden", type=int, default=1024)
    ap.add_argument("--layers", type=int, default=32)
    ap.add_argument("--views", type=int, nargs="+", default=[1, 4], help="images of 256 visual tokens")
    ap.add_argument("--repeats", type=int, default=7, help="measured rounds (after one warm-up round)")
    ap.add_argument("--policy", default="strict_guarded")
    ap.add_argument("--ratio", type=float, default=0.8)
    ap.add_argument("--allocator", nargs="+", choices=MODES, default=["default", "pinned"])
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)  # one mode, one view count: JSON out
    add_markdown_argument(ap)
    return ap.parse_args(argv)


def usage() -> tuple[float, float, float, int]:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return time.perf_counter(), r.ru_utime, r.ru_stime, r.ru_minflt


def measured(fn: Callable[..., Any], *args: Any) -> dict[str, float]:
    """Wall, user, system seconds and minor page faults of ``fn(*args)``."""
    before = usage()
    fn(*args)
    m = dict(zip(FIELDS, (b - a for a, b in zip(before, usage(), strict=True)), strict=True))
    m["off_cpu"] = m["wall"] - m["user"] - m["sys"]
    return m


def rounds(args: argparse.Namespace, views: int) -> list[dict[str, dict[str, float]]]:
    """Each round: condition -> its decode's measurements (the first round is warm-up, dropped)."""
    bench = build_bench("openvla", ModelSize(args.layers, args.hidden), views=views, steps=args.repeats + 2)
    out = []

    def reuse_prefill(handle: jnd_patch.PatchHandle, prev: torch.Tensor, pv: torch.Tensor) -> Any:
        handle.reset()
        bench.prefill(prev)
        return bench.prefill(pv)

    with torch.no_grad():
        for i in range(1, args.repeats + 2):
            prev, pv, row = bench.frames[i - 1], bench.frames[i], {}
            cache = bench.prefill(pv)
            row["vanilla"] = measured(decode_steps, bench, cache, pv)
            del cache
            with jnd_patch.apply(bench.model, bench.estimator, policy=args.policy, ratio=args.ratio) as handle:
                cache = reuse_prefill(handle, prev, pv)
                row["after reuse"] = measured(decode_steps, bench, cache, pv)
                cache = reuse_prefill(handle, prev, pv)
                handle.reset()
            gc.collect()
            row["after reuse, unpatched"] = measured(decode_steps, bench, cache, pv)
            del cache
            if i > 1:
                out.append(row)
    return out


def summary(rows: list[dict[str, dict[str, float]]]) -> dict[str, dict[str, float]]:
    """Per condition: median of each field, and the median and largest ratio to the round's vanilla."""
    out = {}
    for c in CONDITIONS:
        ratios = [r[c]["wall"] / r["vanilla"]["wall"] for r in rows]
        out[c] = {f: statistics.median(r[c][f] for r in rows) for f in SHOWN}
        out[c].update(ratio=statistics.median(ratios), worst=max(ratios))
    return out


def worker(args: argparse.Namespace) -> None:
    torch.set_num_threads(1)
    what = setup(args.allocator[0])
    print(json.dumps({"allocator": what, "summary": summary(rounds(args, args.views[0]))}))


def spawn(mode: str, views: int, args: argparse.Namespace) -> dict[str, Any]:
    """One allocator mode and view count in a fresh process."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--allocator", mode, "--views", str(views),
           "--hidden", str(args.hidden), "--layers", str(args.layers), "--repeats", str(args.repeats),
           "--policy", args.policy, "--ratio", str(args.ratio)]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode:
        raise RuntimeError(f"bench_decode worker ({mode}, {views} view(s)) failed:\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def table(results: list[tuple[str, int, dict[str, Any]]]) -> str:
    lines = ["| allocator | visual tokens | decode of | wall ms (6 steps) | user ms | system ms | off CPU ms "
             "| minor faults | / vanilla (median) | / vanilla (worst round) |", "|---" * 10 + "|"]
    for mode, views, res in results:
        for c in CONDITIONS:
            m = res["summary"][c]
            lines.append(f"| {mode} | {256 * views} | {c} | {1e3 * m['wall']:.0f} | {1e3 * m['user']:.0f} "
                         f"| {1e3 * m['sys']:.0f} | {1e3 * m['off_cpu']:.0f} | {m['faults']:.0f} "
                         f"| {m['ratio']:.3f} | {m['worst']:.3f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> list[tuple[str, int, dict[str, Any]]]:
    args = parse_args(argv)
    if args.worker:
        worker(args)
        return []
    results = [(mode, views, spawn(mode, views, args)) for views in args.views for mode in args.allocator]
    with recorded(args.markdown, "Decode after KV reuse: where the slow steps came from", __file__, argv):
        print(f"OpenVLA-layout random model: {args.layers} layers, hidden {args.hidden}, float32, {cpu_name()}, "
              f"1 torch thread; transformers {transformers.__version__}, torch {torch.__version__}; "
              f"{args.policy} {args.ratio:g} (jnd ranker); median of {args.repeats} rounds after one warm-up, "
              "conditions interleaved per round, each allocator mode in its own process\n")
        print(table(results) + "\n")
        for mode, _, res in results[: len(args.allocator)]:
            print(f"- {mode}: {res['allocator']}")
    return results


if __name__ == "__main__":
    main()
