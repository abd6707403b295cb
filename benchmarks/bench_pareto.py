"""JND-threshold reuse against fixed ratios: relative FLOPs vs action fidelity (open loop), table + PNG.

Rows: ``strict_guarded`` with every ranker at 0.3 / 0.6 / 0.8; ``jnd_threshold`` with no cap
(``ratio=1.0``) at several margins; and ``jnd_threshold`` capped at the same three ratios with a
margin so large that the cap binds first (``margin=100``: the exact budget, filled by the smallest
change relative to the tolerance; the same FLOPs as the fixed-ratio rows). Each threshold row is
run with the trained estimator (``jnd``) and with a control of constant tolerance (``constant
tolerance``: the same test on the feature change alone), so the table says what the learned
tolerance adds to the change. All on the same held-out pairs as ``bench_jnd.py`` (the policy's
held-out demonstrations at its query stride; metrics in ``fidelity.py``). ``--from`` reads rows
that ``bench_jnd.py`` already computed for the same policy and demos instead of recomputing them.
For each threshold row the table names the best ranker at the cheapest fixed ratio that spends at
least as many mean FLOPs (so the baseline never has less compute) and the paired difference on the
same pairs. The plot puts mean relative FLOPs on the x-axis and each metric on
the y-axis, one line per ranker, the threshold points joined by margin (each labelled with it).

    python benchmarks/bench_pareto.py --policy checkpoints/bc-oft-object \
        --estimator checkpoints/bc-oft-object/jnd-estimator.safetensors \
        --demos data/demos/pick_up_the_alphabet_soup_and_place_it_in_the_basket_demo.hdf5 \
        --from out/jnd-oft.json --out out/pareto-oft.json --plot docs/pareto-oft.png \
        --markdown docs/results/pareto-oft.md

Rows resumed from ``--out``, read ``--from`` and computed now are joined one per (setting, ranker),
the newest winning (``unique_rows``). The plot (matplotlib) has one panel per metric, units on
the axes and the legend outside the data.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import torch
from fidelity import (
    METRICS,
    Result,
    Setting,
    add_episode_arguments,
    check_measured_alike,
    constant_estimator,
    estimator_digest,
    fidelity_table,
    load,
    load_episodes,
    paired,
    paired_table,
    resume,
    run,
    save,
    vanilla_responses,
)
from results_page import add_markdown_argument, recorded
from tqdm import tqdm

import jnd_patch

RANKERS = ("jnd", "random", "vla_cache", "fastv", "sparsevlm", "divprune", "vla_pruner")
RATIOS = (0.3, 0.6, 0.8)
MARGINS = (0.25, 0.5, 1.0, 2.0, 4.0)
EVERY_TOKEN = 100.0  # a margin the cap binds before (change / tolerance stays far below 100 here)
CONSTANT = "constant tolerance"
RANDOM_SEEDS = (0, 1, 2)


# what each metric is measured in, for the plot's y axes (see fidelity.deviation)
UNITS = {"agree": "fraction of the 7 action tokens", "KL": "nats, mean over the 7 tokens",
         "L1": "normalised action units", "grip": "fraction of the 8 actions"}
STYLE = {"threshold (jnd)": ("#c81e1e", "D", 2.5), "threshold capped (jnd)": ("#ff6e6e", "s", 2.0),
         f"threshold ({CONSTANT})": ("#000000", "D", 2.0), f"threshold capped ({CONSTANT})": ("#969696", "s", 1.5),
         "jnd": ("#1e5ac8", "o", 1.2), "random": ("#787878", "o", 1.2), "vla_cache": ("#1e963c", "o", 1.2),
         "fastv": ("#c88200", "o", 1.2), "sparsevlm": ("#8c3caa", "o", 1.2), "divprune": ("#0096a0", "o", 1.2),
         "vla_pruner": ("#5a3c14", "o", 1.2)}


def unique_rows(*groups: list[Result]) -> list[Result]:
    """One row per (setting, ranker), the groups given oldest first: of repeats the newest wins.

    ``main`` joins the rows resumed from ``--out``, those read ``--from`` bench_jnd's results and
    those computed now, in that order; without this the fixed-ratio rows of a resumed run with
    ``--from`` were there twice (and printed, plotted and saved twice).
    """
    out: dict[tuple[Setting, str], Result] = {}
    for group in groups:
        for r in group:
            out.pop((r.setting, r.ranker), None)
            out[(r.setting, r.ranker)] = r
    return list(out.values())


def plot_groups(rows: list[Result]) -> dict[str, list[Result]]:
    """The plot's lines: one per fixed-ratio ranker, and the threshold rows by estimator and cap."""
    groups: dict[str, list[Result]] = {}
    for r in rows:
        if r.setting.policy == "jnd_threshold":
            capped = dict(r.setting.options)["margin"] >= EVERY_TOKEN
            name = f"threshold{' capped' if capped else ''} ({r.ranker})"
        else:
            name = r.ranker
        groups.setdefault(name, []).append(r)
    return groups


def plot(rows: list[Result], metrics: list[str], path: Path, title: str) -> None:
    """One panel per metric: mean relative prefill FLOPs (x) against the metric's mean (y), legend outside."""
    from matplotlib.figure import Figure

    groups = plot_groups(rows)
    fig = Figure(figsize=(5.2 * len(metrics) + 2.8, 4.4), layout="constrained")
    axes = fig.subplots(1, len(metrics), squeeze=False)[0]
    for ax, metric in zip(axes, metrics, strict=True):
        name, higher = METRICS[metric]
        for group, rs in sorted(groups.items(), key=lambda kv: (not kv[0].startswith("threshold"), kv[0])):
            colour, marker, width = STYLE.get(group, ("#000000", "o", 1.0))
            pts = sorted((statistics.mean(r.flops), r.mean(metric), r) for r in rs)
            ax.plot([x for x, _, _ in pts], [y for _, y, _ in pts], color=colour, marker=marker, lw=width, ms=5,
                    label=group, zorder=3 if group.startswith("threshold") else 2)
            if group == "threshold (jnd)":  # the margin of each uncapped threshold point
                for x, y, r in pts:
                    ax.annotate(f"α={dict(r.setting.options)['margin']:g}", (x, y), textcoords="offset points",
                                xytext=(4, 4), fontsize=7, color=colour)
        ax.set_xlabel("mean relative prefill FLOPs (fraction of vanilla)")
        ax.set_ylabel(f"{name} ({UNITS.get(metric, '')})")
        ax.set_title(f"{name}: {'higher' if higher else 'lower'} is better", fontsize=10)
        ax.grid(True, alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside right center", title="ranker / policy", fontsize=8)
    fig.suptitle(f"{title}: jnd_threshold against fixed-ratio strict_guarded (open loop, held-out pairs)",
                 fontsize=11)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> list[Result]:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_episode_arguments(p)
    p.add_argument("--estimator", required=True, help="the trained estimator (jnd_threshold and the jnd rows)")
    p.add_argument("--margins", type=float, nargs="+", default=list(MARGINS))
    p.add_argument("--rankers", nargs="+", default=list(RANKERS), help="fixed-ratio strict_guarded rows")
    p.add_argument("--from", dest="source", help="bench_jnd.py results JSON of the same policy and demos")
    p.add_argument("--out", required=True, help="results JSON (resumed when it exists)")
    p.add_argument("--plot", help="PNG to write")
    add_markdown_argument(p)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    title = f"JND-threshold reuse against fixed ratios, open loop: {Path(args.policy).name}"
    with recorded(args.markdown, title, __file__, argv):
        return _run(args)


def _run(args: argparse.Namespace) -> list[Result]:

    data = load_episodes(args)
    target, episodes, pairs = data.target, data.episodes, data.pairs
    est = jnd_patch.load_estimator(args.estimator).eval()
    meta = data.meta(args.policy, estimator=args.estimator, demos=Path(args.demos).name,
                     estimator_sha256=[estimator_digest(args.estimator)])
    fixed = [(Setting("strict_guarded", r), k) for r in RATIOS for k in args.rankers]
    thresholds = [(Setting("jnd_threshold", 1.0, (("margin", m),)), k) for k in ("jnd", CONSTANT)
                  for m in args.margins]
    thresholds += [(Setting("jnd_threshold", r, (("margin", EVERY_TOKEN),)), k) for k in ("jnd", CONSTANT)
                   for r in RATIOS]
    estimators = {"jnd": est, CONSTANT: constant_estimator(est.config)}
    resumed: list[Result] = resume(args.out, meta)
    source: list[Result] = []
    if args.source:
        src_meta, src = load(args.source)  # its jnd rows stand beside this run's: the same episodes and estimator
        check_measured_alike(src_meta, meta, args.source, ("policy", "demo_ids", "sources", "stride", "pairs",
                                                           "estimator_sha256"))
        source = [r for r in src if (r.setting, r.ranker) in set(fixed)]
    done = unique_rows(resumed, source)
    have = {(r.setting, r.ranker) for r in done}
    todo = [sr for sr in fixed + thresholds if sr not in have]
    print(f"{len(todo)} rows to run")
    t0 = time.perf_counter()
    vanilla = vanilla_responses(target, episodes) if todo else []
    bar = tqdm(total=sum(pairs * (len(RANDOM_SEEDS) if k == "random" else 1) for _, k in todo), unit="pair")
    for setting, ranker in todo:
        seeds = RANDOM_SEEDS if ranker == "random" else (0,)
        res = run(target, episodes, vanilla, setting, "jnd" if ranker in estimators else ranker,
                  estimators.get(ranker), seeds, progress=bar)
        res.ranker = ranker
        done = unique_rows(done, [res])
        save([r for r in done if (r.setting, r.ranker) in set(fixed + thresholds)], args.out, meta)
    bar.close()
    print(f"evaluation: {time.perf_counter() - t0:.0f} s\n")

    order = fixed + thresholds
    rows = sorted((r for r in done if (r.setting, r.ranker) in set(order)),
                  key=lambda r: order.index((r.setting, r.ranker)))
    metrics = [m for m in METRICS if m in rows[0].metrics]
    print(fidelity_table(rows, metrics) + "\n")
    fixed_rows = [r for r in rows if r.setting.policy != "jnd_threshold"]
    comparisons, uncompared = [], []
    for r in rows:
        if r.setting.policy != "jnd_threshold":
            continue
        mine = statistics.mean(r.flops)
        costlier = [f for f in fixed_rows if statistics.mean(f.flops) >= mine]
        if not costlier:  # a cheaper baseline would flatter it: no comparison
            uncompared.append(f"- {r.setting.label} ({r.ranker}): FLOPs {mine:.3f}, more than every fixed ratio")
            continue
        near = min(costlier, key=lambda f: abs(statistics.mean(f.flops) - mine))
        same = [f for f in fixed_rows if f.setting == near.setting]  # every ranker at that ratio
        for metric in metrics:
            better = max if METRICS[metric][1] else min
            best = better(same, key=lambda f, m=metric: f.mean(m))
            cmp = paired(r, best, metric)
            cmp.a = f"{r.setting.label} ({r.ranker})"
            cmp.b = f"{best.ranker} @ {best.setting.label} (FLOPs {statistics.mean(best.flops):.3f})"
            comparisons.append((f"FLOPs {statistics.mean(r.flops):.3f}", cmp))
    learned = []
    for r in rows:
        twin = next((c for c in rows if c.setting == r.setting and c.ranker == CONSTANT), None)
        if r.setting.policy == "jnd_threshold" and r.ranker == "jnd" and twin is not None:
            for metric in metrics:
                learned.append((f"FLOPs {statistics.mean(r.flops):.3f} vs {statistics.mean(twin.flops):.3f}",
                                paired(r, twin, metric)))
    print("paired: each jnd_threshold row against the best ranker at the cheapest fixed ratio spending at least "
          "as many mean FLOPs (gain > 0 favours jnd_threshold):\n")
    print(paired_table(comparisons))
    if uncompared:
        print("\nnot compared (no fixed ratio spends as many FLOPs):\n\n" + "\n".join(uncompared))
    if learned:
        print("\npaired: what the learned tolerance adds, trained estimator against constant tolerance in the same "
              "setting (gain > 0 favours the trained estimator):\n")
        print(paired_table(learned))
    if args.plot:
        plot(rows, metrics, Path(args.plot), Path(args.policy).name)
        print(f"\nplot: {args.plot}")
        if args.markdown:  # the page shows the plot, linked relative to the page
            link = os.path.relpath(Path(args.plot).resolve(), Path(args.markdown).resolve().parent)
            print(f"\n![relative FLOPs against each metric]({Path(link).as_posix()})")
    return rows


if __name__ == "__main__":
    main()
