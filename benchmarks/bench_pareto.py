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
the y-axis, one line per ranker, the threshold points joined by margin.

    python benchmarks/bench_pareto.py --policy checkpoints/bc-oft-object0 \
        --estimator checkpoints/bc-oft-object0/jnd-estimator.safetensors \
        --demos data/demos/pick_up_the_alphabet_soup_and_place_it_in_the_basket_demo.hdf5 \
        --from out/jnd-oft.json --out out/pareto-oft.json --plot out/pareto-oft.png
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch
from fidelity import (
    METRICS,
    Result,
    Setting,
    add_episode_arguments,
    constant_estimator,
    fidelity_table,
    load,
    load_episodes,
    paired,
    paired_table,
    run,
    save,
    vanilla_responses,
)
from tqdm import tqdm

import jnd_patch

RANKERS = ("jnd", "random", "vla_cache", "fastv", "sparsevlm", "divprune", "vla_pruner")
RATIOS = (0.3, 0.6, 0.8)
MARGINS = (0.25, 0.5, 1.0, 2.0, 4.0)
EVERY_TOKEN = 100.0  # a margin the cap binds before (change / tolerance stays far below 100 here)
CONSTANT = "constant tolerance"
RANDOM_SEEDS = (0, 1, 2)


def plot(rows: list[Result], metrics: list[str], path: Path, title: str) -> None:
    """One panel per metric: mean relative FLOPs (x) against the metric's mean (y)."""
    from PIL import Image, ImageDraw

    w, h, pad = 700, 400, 60
    panels = [Image.new("RGB", (w, h), "white") for _ in metrics]
    colours = {"threshold (jnd)": (200, 30, 30), "threshold capped (jnd)": (255, 110, 110),
               f"threshold ({CONSTANT})": (0, 0, 0), f"threshold capped ({CONSTANT})": (150, 150, 150),
               "jnd": (30, 90, 200), "random": (120, 120, 120),
               "vla_cache": (30, 150, 60), "fastv": (200, 130, 0), "sparsevlm": (140, 60, 170),
               "divprune": (0, 150, 160), "vla_pruner": (90, 60, 20)}
    groups: dict[str, list[Result]] = {}
    for r in rows:
        if r.setting.policy == "jnd_threshold":
            capped = dict(r.setting.options)["margin"] >= EVERY_TOKEN
            name = f"threshold{' capped' if capped else ''} ({r.ranker})"
        else:
            name = r.ranker
        groups.setdefault(name, []).append(r)
    xs = [statistics.mean(r.flops) for r in rows]
    x0, x1 = min(xs) - 0.02, max(xs) + 0.02
    for panel, metric in zip(panels, metrics, strict=True):
        d = ImageDraw.Draw(panel)
        ys = [r.mean(metric) for r in rows]
        y0, y1 = min(ys), max(ys)
        if y1 - y0 < 1e-6:  # a flat metric: give the axis some height
            y0, y1 = y0 - 0.01, y1 + 0.01
        y0, y1 = y0 - 0.05 * (y1 - y0 + 1e-9), y1 + 0.05 * (y1 - y0 + 1e-9)

        def at(x: float, y: float, y0=y0, y1=y1) -> tuple[float, float]:
            return pad + (x - x0) / (x1 - x0) * (w - 1.5 * pad), h - pad - (y - y0) / (y1 - y0) * (h - 1.6 * pad)

        d.rectangle([pad, 0.6 * pad, w - 0.5 * pad, h - pad], outline="black")
        for i in range(5):
            xv, yv = x0 + i * (x1 - x0) / 4, y0 + i * (y1 - y0) / 4
            d.text((at(xv, y0)[0] - 12, h - pad + 6), f"{xv:.2f}", fill="black")
            d.text((4, at(x0, yv)[1] - 6), f"{yv:.3f}", fill="black")
        d.text((w / 2 - 60, h - 22), "mean relative FLOPs", fill="black")
        d.text((pad, 8), f"{METRICS[metric][0]} ({'higher' if METRICS[metric][1] else 'lower'} is better) - {title}",
               fill="black")
        for k, (name, rs) in enumerate(sorted(groups.items())):
            pts = sorted(at(statistics.mean(r.flops), r.mean(metric)) for r in rs)
            c = colours.get(name, (0, 0, 0))
            if len(pts) > 1:
                d.line(pts, fill=c, width=3 if name.startswith("threshold") else 1)
            for x, y in pts:
                d.ellipse([x - 3, y - 3, x + 3, y + 3], fill=c)
            d.text((w - 3.6 * pad, 0.7 * pad + 12 * k), name, fill=c)
    sheet = Image.new("RGB", (w * len(panels), h), "white")
    for i, panel in enumerate(panels):
        sheet.paste(panel, (i * w, 0))
    path.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(path)


def main(argv: list[str] | None = None) -> list[Result]:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_episode_arguments(p)
    p.add_argument("--estimator", required=True, help="the trained estimator (jnd_threshold and the jnd rows)")
    p.add_argument("--margins", type=float, nargs="+", default=list(MARGINS))
    p.add_argument("--rankers", nargs="+", default=list(RANKERS), help="fixed-ratio strict_guarded rows")
    p.add_argument("--from", dest="source", help="bench_jnd.py results JSON of the same policy and demos")
    p.add_argument("--out", required=True, help="results JSON (resumed when it exists)")
    p.add_argument("--plot", help="PNG to write")
    args = p.parse_args(argv)
    torch.set_num_threads(1)

    data = load_episodes(args)
    target, episodes, pairs, demo_ids, stride = data.target, data.episodes, data.pairs, data.demo_ids, data.stride
    est = jnd_patch.load_estimator(args.estimator).eval()
    meta = data.meta(args.policy, estimator=args.estimator, demos=Path(args.demos).name)
    fixed = [(Setting("strict_guarded", r), k) for r in RATIOS for k in args.rankers]
    thresholds = [(Setting("jnd_threshold", 1.0, (("margin", m),)), k) for k in ("jnd", CONSTANT)
                  for m in args.margins]
    thresholds += [(Setting("jnd_threshold", r, (("margin", EVERY_TOKEN),)), k) for k in ("jnd", CONSTANT)
                   for r in RATIOS]
    estimators = {"jnd": est, CONSTANT: constant_estimator(est.config)}
    done: list[Result] = load(args.out)[1] if Path(args.out).exists() else []
    if args.source:
        src_meta, src = load(args.source)
        if (src_meta["policy"], src_meta["demo_ids"], src_meta["stride"]) != (args.policy, demo_ids, stride):
            raise SystemExit(f"{args.source} was measured on other episodes or another policy: {src_meta}")
        done += [r for r in src if (r.setting, r.ranker) in set(fixed)]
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
        done.append(res)
        save([r for r in done if (r.setting, r.ranker) in set(fixed + thresholds)], args.out, meta)
    bar.close()
    print(f"evaluation: {time.perf_counter() - t0:.0f} s\n")

    order = fixed + thresholds
    rows = sorted((r for r in done if (r.setting, r.ranker) in set(order)),
                  key=lambda r: order.index((r.setting, r.ranker)))
    metrics = [m for m in METRICS if m in rows[0].metrics]
    print(fidelity_table(rows, metrics) + "\n")
    fixed_rows = [r for r in rows if r.setting.policy != "jnd_threshold"]
    comparisons = []
    for r in rows:
        if r.setting.policy != "jnd_threshold":
            continue
        mine = statistics.mean(r.flops)
        costlier = [f for f in fixed_rows if statistics.mean(f.flops) >= mine] or fixed_rows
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
    if learned:
        print("\npaired: what the learned tolerance adds, trained estimator against constant tolerance in the same "
              "setting (gain > 0 favours the trained estimator):\n")
        print(paired_table(learned))
    if args.plot:
        plot(rows, metrics, Path(args.plot), Path(args.policy).name)
        print(f"\nplot: {args.plot}")
    return rows


if __name__ == "__main__":
    main()
