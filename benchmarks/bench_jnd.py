"""What Action-JND buys: every ranker side by side on a trained, vision-dependent policy (open loop).

Replays the demonstrations the policy never saw in training (its provenance's held-out split) at
its query stride and compares each patched run with the unpatched policy on the same observations
(see ``fidelity.py`` for the metrics). Rows: the trained estimator(s) (``jnd``), the same
architecture untrained (``jnd (untrained)``, seed 0), ``random`` (per-pair mean over 3 seeds) and
the proxy rankers ``vla_cache``, ``fastv``, ``sparsevlm``, ``divprune``, ``vla_pruner``. Then a
paired comparison of ``jnd`` against the best proxy of each setting on the same pairs (bootstrap
95 % interval of the mean gain, wins / losses, two-sided sign test). Results are written to
``--out`` after every row, and a rerun with the same ``--out`` skips the rows already there.

    python benchmarks/bench_jnd.py --policy checkpoints/bc-oft-object \
        --estimator checkpoints/bc-oft-object/jnd-estimator.safetensors \
        --demos data/demos/pick_up_the_alphabet_soup_and_place_it_in_the_basket_demo.hdf5 --out out/jnd-oft.json \
        --markdown docs/results/jnd-oft.md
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
    best_proxy,
    estimator_digest,
    fidelity_table,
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

PROXIES = ("random", "vla_cache", "fastv", "sparsevlm", "divprune", "vla_pruner")
RANDOM_SEEDS = (0, 1, 2)
UNTRAINED = "jnd (untrained)"


def parse_setting(text: str) -> Setting:
    """``policy:ratio[:key=value,...]``, e.g. ``budgeted:0.875:compress_views=0`` or
    ``budgeted:0.875:per_view_budget=True`` (views joined by ``+``, True / False, integers, else a float)."""
    parts = text.split(":")
    options = []
    for kv in parts[2].split(",") if len(parts) > 2 else ():
        k, v = kv.split("=")
        value = (tuple(int(x) for x in v.split("+")) if k == "compress_views" else
                 v == "True" if v in ("True", "False") else int(v) if v.lstrip("-").isdigit() else float(v))
        options.append((k, value))
    return Setting(parts[0], float(parts[1]), tuple(sorted(options)))  # one label whatever the order typed


def default_settings(views: int) -> list[Setting]:
    base = [Setting("strict_guarded", r) for r in (0.3, 0.6, 0.8)]
    base += [Setting("budgeted", r) for r in (0.5, 0.75, 0.875)]
    if views == 2:  # OFT: also compress the primary view only
        base += [Setting(s.policy, s.ratio, (("compress_views", (0,)),)) for s in base]
    return base


def margin_choice(rows: list[Result], target: float) -> str:
    """The margin rule, per cap: the smallest ``jnd_threshold`` margin whose mean relative FLOPs is at
    most ``target``, i.e. the least reuse that meets the FLOPs goal (the trained estimator's rows)."""
    lines = [f"margin rule: the smallest margin with mean relative FLOPs <= {target:g}\n"]
    caps = sorted({r.setting.ratio for r in rows if r.setting.policy == "jnd_threshold"})
    for cap in caps:
        here = sorted((dict(r.setting.options)["margin"], statistics.mean(r.flops)) for r in rows
                      if r.setting.policy == "jnd_threshold" and r.setting.ratio == cap and r.ranker == "jnd")
        ok = [m for m, f in here if f <= target]
        tried = ", ".join(f"{m:g}: {f:.3f}" for m, f in here)
        lines.append(f"- cap {cap:g}: " + (f"margin {min(ok):g}" if ok else "no margin meets it")
                     + f" (margin: mean relative FLOPs; {tried})")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> list[Result]:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_episode_arguments(p)
    p.add_argument("--estimator", nargs="+", required=True, help="trained estimator file(s); several: one row each")
    p.add_argument("--settings", nargs="+", help="policy:ratio[:compress_views=0] (default: the issue's grid)")
    p.add_argument("--rankers", nargs="+", default=["jnd", UNTRAINED, *PROXIES])
    p.add_argument("--out", required=True, help="results JSON (resumed when it exists)")
    p.add_argument("--flops-target", type=float, help="name the smallest jnd_threshold margin (per cap) whose mean "
                   "relative FLOPs is at most this: the margin rule for the closed-loop grid")
    add_markdown_argument(p)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    with recorded(args.markdown, f"Every ranker side by side, open loop: {Path(args.policy).name}", __file__, argv):
        return _run(args)


def _run(args: argparse.Namespace) -> list[Result]:

    data = load_episodes(args)
    target, episodes, pairs = data.target, data.episodes, data.pairs
    estimators = {}
    for path in args.estimator:
        key = "jnd" if len(args.estimator) == 1 else f"jnd[{Path(path).stem}]"
        if key in estimators:
            raise SystemExit(f"--estimator: two files named {Path(path).name}; their rows would share the name "
                             f"{key}: rename one")
        estimators[key] = jnd_patch.load_estimator(path).eval()
    torch.manual_seed(0)
    estimators[UNTRAINED] = jnd_patch.JNDEstimator(next(iter(estimators.values())).config).eval()
    settings = [parse_setting(s) for s in args.settings] if args.settings else default_settings(target.views)
    rankers = [r for r in args.rankers if r != "jnd"] + ([] if "jnd" not in args.rankers else
                                                           [k for k in estimators if k != UNTRAINED])
    meta = data.meta(args.policy, estimators=args.estimator, demos=Path(args.demos).name,
                     estimator_sha256=[estimator_digest(p) for p in args.estimator])
    done: list[Result] = resume(args.out, meta)
    have = {(r.setting.label, r.ranker) for r in done}

    t0 = time.perf_counter()
    todo = [(s, r) for s in settings for r in rankers if (s.label, r) not in have
            and (s.policy != "jnd_threshold" or r in estimators)]  # the threshold is the estimator's test
    vanilla = vanilla_responses(target, episodes) if todo else []
    bar = tqdm(total=sum(pairs * (len(RANDOM_SEEDS) if r == "random" else 1) for _, r in todo), unit="pair")
    for setting, ranker in todo:
        est = estimators.get(ranker)
        name = "jnd" if est is not None else ranker
        seeds = RANDOM_SEEDS if ranker == "random" else (0,)
        res = run(target, episodes, vanilla, setting, name, est, seeds, progress=bar)
        res.ranker = ranker
        done.append(res)
        save(done, args.out, meta)
    bar.close()
    print(f"evaluation: {time.perf_counter() - t0:.0f} s for {len(todo)} rows (the rest read from {args.out})\n")

    order = {r: i for i, r in enumerate(rankers)}
    rows = sorted((r for r in done if r.setting in settings and r.ranker in order),
                  key=lambda r: (settings.index(r.setting), order[r.ranker]))
    metrics = [m for m in METRICS if m in rows[0].metrics]
    print(f"deviation from the unpatched policy on {data.part} pairs (mean ± sd over pairs; "
          f"compressed = achieved ratio):\n\n{fidelity_table(rows, metrics)}\n")
    jnd_rows = [k for k in estimators if k != UNTRAINED]
    comparisons = []
    for setting in settings:
        here = [r for r in rows if r.setting == setting]
        for label in jnd_rows:
            mine = next((r for r in here if r.ranker == label), None)
            if mine is None:
                continue
            for metric in metrics:
                proxies = [r for r in here if r.ranker in PROXIES]
                if proxies:
                    comparisons.append((setting.label, paired(mine, best_proxy(proxies, metric, ()), metric)))
    if len(jnd_rows) > 1:  # a sweep: one line per estimator, its mean first metric per setting
        metric = metrics[0] if metrics[0] != "agree" else "KL"
        lines = ["| estimator | " + " | ".join(s.label for s in settings) + " | mean |",
                 "|" + "---|" * (len(settings) + 2)]
        for label in jnd_rows:
            vals = [next((r.mean(metric) for r in rows if r.setting == s and r.ranker == label), float("nan"))
                    for s in settings]
            lines.append(f"| {label} | " + " | ".join(f"{v:.4f}" for v in vals) + f" | {sum(vals) / len(vals):.4f} |")
        print(f"sweep: mean {METRICS[metric][0]} per setting ({'higher' if METRICS[metric][1] else 'lower'} "
              f"is better)\n\n" + "\n".join(lines) + "\n")
    if args.flops_target is not None:
        print(margin_choice(rows, args.flops_target))
    if comparisons:
        print("paired: jnd against the best proxy ranker of each setting and metric (gain > 0 favours jnd):\n")
        print(paired_table(comparisons))
    return rows


if __name__ == "__main__":
    main()
