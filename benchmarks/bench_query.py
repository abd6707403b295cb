"""Query latency of a trained policy under each closed-loop row, side by side in one interleaved run.

The latency column of the closed-loop table. A rollout times its queries on a CPU shared with the
simulator and with the other shard, and every row in a different episode, so its latencies do not
compare rows. Here every row has its own copy of the policy (its own stale K/V), and all rows
answer the same held-out observations, query by query, in an order that rotates each query; the
whole ``policy.predict`` is timed (inputs, prefill, OpenVLA's decode). ``handle.reset()`` starts
each episode, as in closed loop. The first query of an episode (a full prefill for every row) is
left out of the medians. Per row: the median query time, the median of its paired ratio to
vanilla's on the same query (with the 10th-90th percentile range), the control rate (actions
per second: OFT queries once per 8 actions), mean relative FLOPs and the achieved ratio.

    python benchmarks/bench_query.py --policy checkpoints/NAME --demos DEMOS \
        --estimator checkpoints/NAME/jnd-estimator.safetensors --margin 0.5 --episodes 4 --max-queries 12 \
        --markdown docs/results/query-latency-NAME.md

``--rows`` takes ``none`` or ``POLICY:RATIO:RANKER`` (default: the key rows of the suite grid).
Run it on a quiet machine: nothing else should share the CPU.
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from allocator import MODES
from allocator import setup as setup_allocator
from bench_speed import cpu_name
from fidelity import add_episode_arguments, query_episodes, selected_sources
from results_page import add_markdown_argument, recorded

import jnd_patch
from jnd_patch.families.loading import load_policy

KEY_ROWS = ("none", "budgeted:0.875:jnd", "budgeted:0.875:vla_pruner", "budgeted:0.875:vla_cache",
            "jnd_threshold:0.6:jnd")


@dataclass
class Row:
    """One closed-loop row: its own policy copy, the patch on it, and what each query cost."""

    spec: str
    policy: Any
    handle: Any = None
    seconds: dict[tuple[int, int, int], float] = field(default_factory=dict)  # (pass, episode, query) -> s
    flops: list[float] = field(default_factory=list)
    achieved: list[float] = field(default_factory=list)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_episode_arguments(p)
    p.add_argument("--estimator", default=None, help="the jnd ranker's estimator (needed by jnd rows)")
    p.add_argument("--rows", nargs="+", default=list(KEY_ROWS), help="none | POLICY:RATIO:RANKER")
    p.add_argument("--margin", type=float, default=None, help="jnd_threshold's margin (needed by its rows)")
    p.add_argument("--episodes", type=int, default=4, help="held-out demonstrations replayed (default 4; "
                                                        "--max-queries: queries each, default 12)")
    p.add_argument("--passes", type=int, default=2, help="times the episodes are replayed")
    p.add_argument("--allocator", choices=MODES, default="pinned", help="see benchmarks/allocator.py")
    add_markdown_argument(p)
    args = p.parse_args(argv)
    args.max_queries = args.max_queries or 12
    for spec in args.rows:
        parts = spec.split(":")
        if spec != "none" and (len(parts) != 3 or not _is_float(parts[1])):
            p.error(f"--rows {spec!r}: write none or POLICY:RATIO:RANKER, e.g. budgeted:0.875:jnd")
        if spec != "none" and parts[2] == "jnd" and args.estimator is None:
            p.error(f"--rows {spec!r} ranks with jnd: pass --estimator")
        if spec != "none" and parts[0] == "jnd_threshold" and args.margin is None:
            p.error(f"--rows {spec!r}: pass --margin (chosen on held-out demonstrations)")
    if "none" not in args.rows:
        p.error("--rows needs none (vanilla): every ratio is paired with it")
    return args


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def make_rows(args: argparse.Namespace) -> list[Row]:
    estimator = jnd_patch.load_estimator(args.estimator).eval() if args.estimator else None
    rows = []
    for spec in args.rows:
        policy = load_policy(args.policy)  # a copy per row: each keeps its own stale K/V
        row = Row(spec, policy)
        if spec != "none":
            name, ratio, ranker = spec.split(":")
            options = {"margin": args.margin} if name == "jnd_threshold" else {}
            row.handle = jnd_patch.apply(policy.model, estimator if ranker == "jnd" else None, policy=name,
                                         ratio=float(ratio), ranker=ranker, **options)
        rows.append(row)
    return rows


def measure(rows: list[Row], episodes: list, passes: int) -> None:
    """Every row answers every observation; the order rotates each query; the first query is not timed."""
    for k in range(passes):
        for e, episode in enumerate(episodes):
            for row in rows:
                if row.handle is not None:
                    row.handle.reset()
            for q, sample in enumerate(episode):
                shift = (k * len(episodes) + e + q) % len(rows)
                for row in rows[shift:] + rows[:shift]:
                    t0 = time.perf_counter()
                    row.policy.predict(list(sample.frames), sample.instruction, sample.proprio)
                    seconds = time.perf_counter() - t0
                    if q == 0:
                        continue
                    row.seconds[(k, e, q)] = seconds
                    if row.handle is not None and k == 0:
                        report = row.handle.last_step
                        row.flops.append(report.relative_flops)
                        row.achieved.append(report.achieved_ratio)


def table(rows: list[Row], chunk: int) -> str:
    vanilla = next(r for r in rows if r.spec == "none")
    lines = ["| row | timed queries | query ms (median) | / vanilla, paired (median) | 10th-90th pct | "
             "actions / s | rel. FLOPs | achieved ratio |", "|" + "---|" * 8]
    for r in rows:
        ratios = np.array([r.seconds[key] / vanilla.seconds[key] for key in vanilla.seconds])
        ms = 1000 * statistics.median(r.seconds.values())
        flops = f"{statistics.mean(r.flops):.3f}" if r.flops else "1.000"
        achieved = (f"{statistics.mean(r.achieved):.3f} ± {statistics.pstdev(r.achieved):.3f}" if r.achieved
                    else "0")
        lines.append(f"| {r.spec} | {len(r.seconds)} | {ms:.1f} | {np.median(ratios):.3f} | "
                     f"{np.percentile(ratios, 10):.3f}-{np.percentile(ratios, 90):.3f} | {chunk * 1000 / ms:.1f} | "
                     f"{flops} | {achieved} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(1)
    with recorded(args.markdown, f"Query latency side by side: {Path(args.policy).name}", __file__, argv):
        allocator = setup_allocator(args.allocator)
        rows = make_rows(args)
        vanilla = rows[args.rows.index("none")].policy
        sources = selected_sources(args)[1][: args.episodes]
        episodes = query_episodes(sources, vanilla.views, vanilla.chunk, args.max_queries)
        measure(rows, episodes, args.passes)
        names = ", ".join(f"{p.name}:demo_{i}" for p, i in sources)
        print(f"{args.policy} on {len(episodes)} held-out demonstrations ({names}), up to {args.max_queries} "
              f"queries each at its query stride ({vanilla.chunk}), {args.passes} passes; "
              f"{cpu_name()}, one torch thread; {allocator}; the first query of each episode is not timed"
              + (f"; jnd_threshold margin {args.margin}" if args.margin is not None else "") + "\n")
        print(table(rows, vanilla.chunk))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
