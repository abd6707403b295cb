"""Open-loop action fidelity of a patched policy on held-out demonstration episodes.

Shared by ``bench_jnd.py`` (every ranker at fixed ratios) and ``bench_pareto.py`` (the
``jnd_threshold`` policy against fixed ratios). An episode is replayed query by query at the
policy's own query stride (OFT: every 8th frame, one chunk apart; OpenVLA: every frame), with
``handle.reset()`` at its start, so stale K/V always come from the patched run's previous query as
in closed loop; the first query of an episode has no previous step and is not scored. Each scored
query (a *pair*: previous and current frame) compares the patched response with the unpatched
one on the same observation:

- OpenVLA layout: agreement of the 7 greedy action tokens, KL(P_vanilla || P_patched) over the
  256 action bins at the 7 decode positions, each model at its own greedy decode (after the first
  token they disagree on, the two distributions condition on different prefixes; the token
  agreement counts that disagreement);
- OFT layout: L1 between the (8, 7) normalised action chunks (summed over the 7 dimensions,
  mean over the 8 steps), and agreement of the gripper command (open / close at 0.5) over the chunk.

Paired statistics compare two rankers on the same pairs, with the episode as the unit: the pairs
of one episode share its scene and the stale K/V of its previous queries, so they are not
independent. The sign test counts episodes whose mean difference favours one side; the 95 %
interval of the mean difference per pair is a bootstrap that resamples whole episodes.
"""

from __future__ import annotations

import json
import math
import statistics
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

import jnd_patch
from jnd_patch.errors import DemoFileError
from jnd_patch.libero.splits import policy_split
from jnd_patch.training.data import ObservationSample, read_libero_hdf5
from jnd_patch.training.objective import discrete_action_kl

# metric -> (label, higher is better)
METRICS = {"agree": ("token agreement", True), "KL": ("KL (bins)", False), "L1": ("chunk L1", False),
           "grip": ("gripper agreement", True)}
GRIPPER_OPEN = 0.5  # the BC policies regress the gripper as (1 - g) / 2 in [0, 1]


@dataclass(frozen=True)
class Setting:
    """One compression setting: a policy, its ratio, and its options (``compress_views``, ``margin``)."""

    policy: str
    ratio: float
    options: tuple[tuple[str, object], ...] = ()

    @property
    def label(self) -> str:
        extra = " ".join(f"{k}={v}" for k, v in self.options)
        return f"{self.policy} {self.ratio:g}" + (f" {extra}" if extra else "")

    def kwargs(self) -> dict:
        return dict(self.options)


@dataclass
class Result:
    """Per-pair metrics of one (setting, ranker) run; ``seeds`` > 1 rows hold per-pair seed means."""

    setting: Setting
    ranker: str
    metrics: dict[str, list[float]] = field(default_factory=dict)
    flops: list[float] = field(default_factory=list)
    achieved: list[float] = field(default_factory=list)
    seeds: int = 1
    primary_kept: list[float] = field(default_factory=list)  # two views: share of the kept tokens in view 0
    lengths: list[int] = field(default_factory=list)  # scored pairs of each episode, in order: the tests' unit

    def mean(self, key: str) -> float:
        return statistics.mean(self.metrics[key])

    def sd(self, key: str) -> float:
        return statistics.pstdev(self.metrics[key])

    def to_dict(self) -> dict:
        return {"setting": self.setting.label, "policy": self.setting.policy, "ratio": self.setting.ratio,
                "options": dict(self.setting.options), "ranker": self.ranker, "seeds": self.seeds,
                "metrics": self.metrics, "flops": self.flops, "achieved": self.achieved,
                "primary_kept": self.primary_kept, "lengths": self.lengths}


# ---- data ---------------------------------------------------------------------------------------
def heldout_demos(policy_dir: str | Path) -> list[int]:
    """The episode ids the policy's own training held out (from its provenance)."""
    cfg = json.loads((Path(policy_dir) / "config.json").read_text())
    held = cfg.get("provenance", {}).get("data", {}).get("heldout_episodes")
    if not held:
        raise SystemExit(f"{policy_dir}/config.json has no provenance.heldout_episodes; pass --demo-ids")
    return [int(i) for i in held]


def heldout_sources(policy_dir: str | Path, demos: str | Path) -> list[tuple[Path, int]]:
    """(file, demo index) of the policy's held-out demonstrations in ``demos`` (a file or a directory)."""
    try:
        return policy_split(policy_dir, demos)["heldout"]
    except DemoFileError as exc:
        raise SystemExit(str(exc)) from None


def query_episodes(sources: Sequence[tuple[Path, int]], views: int, stride: int,
                   max_queries: int | None) -> list[list[ObservationSample]]:
    """Episodes as the policy queries them: every ``stride``-th frame, at most ``max_queries``, in ``sources`` order."""
    by_file: dict[Path, list[int]] = {}
    for path, demo in sources:
        by_file.setdefault(Path(path), []).append(demo)
    eps: dict[tuple[Path, int], list[ObservationSample]] = {}
    for path, demos in by_file.items():
        for s in read_libero_hdf5(path, views=views, every=stride, demos=demos):
            ep = eps.setdefault((path, s.episode), [])
            if max_queries is None or len(ep) < max_queries:
                ep.append(s)
    return [eps[(Path(p), d)] for p, d in sources if (Path(p), d) in eps]


def add_episode_arguments(p) -> None:
    """The flags that pick the policy and its held-out episodes (shared by the fidelity benchmarks)."""
    p.add_argument("--policy", required=True, help="a trained policy directory (checkpoints/bc-...)")
    p.add_argument("--demos", required=True, help="the LIBERO HDF5 demonstration file or directory the policy was "
                                                  "trained on")
    p.add_argument("--demo-ids", type=int, nargs="+", help="demo_i indices of one --demos file to replay (default: "
                                                           "the policy's held-out split)")
    p.add_argument("--validation", metavar="SPLIT_JSON", help="replay the validation demos of a "
                   "python -m jnd_patch.training.demo_shards split (OUT/split.json) in --demos instead: where an "
                   "estimator's settings are chosen, leaving the held-out demos to the benchmarks")
    p.add_argument("--max-queries", type=int, default=None, help="queries per episode (default: all)")


@dataclass
class Episodes:
    """The policy (as a training target), its query stride and the held-out episodes it is replayed on."""

    target: object
    stride: int
    demo_ids: list[int]
    episodes: list[list[ObservationSample]]
    sources: list[str] = field(default_factory=list)  # "file:demo_i" of each episode (ids repeat across files)
    part: str = "held-out"  # which demos: held-out (the policy's split), validation, selected (--demo-ids)

    @property
    def pairs(self) -> int:
        return sum(len(e) - 1 for e in self.episodes)

    def meta(self, policy: str, **extra) -> dict:
        return {"policy": policy, "demo_ids": self.demo_ids, "sources": self.sources, "stride": self.stride,
                "pairs": self.pairs, **extra}


def validation_sources(split_json: str | Path, demos: str | Path) -> list[tuple[Path, int]]:
    """(file, demo index) of the ``validation`` part of a ``demo_shards`` split, files found in ``demos``."""
    try:
        part = json.loads(Path(split_json).read_text())["validation"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise SystemExit(f"--validation {split_json}: not a demo_shards split.json with a 'validation' part "
                         f"({exc!r}); pass OUT/split.json of python -m jnd_patch.training.demo_shards") from None
    root = Path(demos)
    missing = sorted(name for name in part if not (root / name).is_file())
    if not root.is_dir() or missing:
        raise SystemExit(f"--validation {split_json}: {missing or 'its files'} not in --demos {demos}; pass the "
                         "demonstration directory the split was made from")
    return [(root / name, int(i)) for name, ids in sorted(part.items()) for i in ids]


def selected_sources(args) -> tuple[list[int], list[tuple[Path, int]]]:
    """``--validation`` demos, ``--demo-ids`` of one ``--demos`` file, else the policy's held-out split:
    (ids, (file, demo index))."""
    if args.validation:
        if args.demo_ids:
            raise SystemExit("--validation and --demo-ids both pick the demos: pass one of them")
        sources = validation_sources(args.validation, args.demos)
        return [i for _, i in sources], sources
    if args.demo_ids:
        if Path(args.demos).is_dir():
            raise SystemExit("--demo-ids picks demo_i of one file: pass --demos FILE, or leave --demo-ids out")
        return list(args.demo_ids), [(Path(args.demos), i) for i in args.demo_ids]
    return heldout_demos(args.policy), heldout_sources(args.policy, args.demos)


def load_episodes(args) -> Episodes:
    from jnd_patch.families.loading import load_policy
    from jnd_patch.training.train import load_target

    target = load_target(args.policy)
    stride = load_policy(args.policy).chunk
    demo_ids, sources = selected_sources(args)
    eps = query_episodes(sources, target.views, stride, args.max_queries)
    part = "validation" if args.validation else "selected" if args.demo_ids else "held-out"
    print(f"{args.policy}: {len(eps)} {part} demos {demo_ids}, query stride {stride}, "
          f"{sum(len(e) - 1 for e in eps)} scored pairs")
    return Episodes(target, stride, demo_ids, eps, [f"{Path(p).name}:{i}" for p, i in sources], part)


# ---- responses ----------------------------------------------------------------------------------
def respond(target, sample: ObservationSample):
    """The model's action response: (tokens, logits) for the OpenVLA layout, the chunk for OFT."""
    x = target.inputs(sample)
    with torch.no_grad():
        if x.proprio is not None:
            return target.model.action_chunk(x.input_ids, x.pixel_values, x.proprio)
        return target.model.predict_action_tokens(x.input_ids, x.pixel_values)


def deviation(ref, got) -> dict[str, float]:
    if isinstance(ref, torch.Tensor):
        grip = ((ref[..., 6] > GRIPPER_OPEN) == (got[..., 6] > GRIPPER_OPEN)).float().mean()
        return {"L1": float((ref - got).abs().sum(-1).mean()), "grip": float(grip)}
    return {"agree": float((ref[0] == got[0]).float().mean()), "KL": float(discrete_action_kl(ref[1], got[1]))}


def vanilla_responses(target, episodes: list[list[ObservationSample]]) -> list[list]:
    return [[respond(target, s) for s in e] for e in episodes]


def replay(handle, target, episodes: list[list[ObservationSample]], vanilla: list[list]
           ) -> Iterator[tuple[dict[str, float], jnd_patch.StepReport]]:
    """The scored pairs of ``episodes`` under an applied ``handle``: (``deviation`` from vanilla, the step's report).

    ``handle.reset()`` at each episode's start; its first query (no previous step) runs but is not scored.
    """
    for e, refs in zip(episodes, vanilla, strict=True):
        handle.reset()
        for t, (s, ref) in enumerate(zip(e, refs, strict=True)):
            got = respond(target, s)
            if t > 0:
                yield deviation(ref, got), handle.last_step


def constant_estimator(config) -> jnd_patch.JNDEstimator:
    """A control: the same tolerance ``||G(f)|| = bound * sqrt(dim) / 2`` for every token, so a
    JND test on it is a test of the feature change alone."""
    est = jnd_patch.JNDEstimator(config)
    with torch.no_grad():
        for view in est.views:
            view.head.weight.zero_()
            view.head.bias.fill_(math.atanh(0.5))
    return est.eval()


def primary_kept(report: jnd_patch.StepReport, views: int) -> float:
    """Of the visual tokens a step kept whole (not pruned, or not reused at the deepest layer), the
    share in the first view (agentview): a ranking can spend a joint budget on one view alone."""
    per_view = report.num_visual // views
    compressed = report.selected if report.selected is not None else torch.empty(0, dtype=torch.long)
    kept = report.num_visual - compressed.numel()
    kept_primary = per_view - int((compressed < per_view).sum())
    return kept_primary / kept if kept else float("nan")


def run(target, episodes, vanilla, setting: Setting, ranker: str, estimator, seeds: Sequence[int] = (0,),
        progress=None) -> Result:
    """Replay the episodes under one setting; metrics per scored pair (mean over ``seeds``)."""
    per_seed: list[dict[str, list[float]]] = []
    res = Result(setting, ranker, seeds=len(seeds), lengths=[max(len(e) - 1, 0) for e in episodes])
    for seed in seeds:
        m: dict[str, list[float]] = {}
        with jnd_patch.apply(target.model, estimator, policy=setting.policy, ratio=setting.ratio, seed=seed,
                             ranker=ranker, **setting.kwargs()) as handle:
            for dev, rep in replay(handle, target, episodes, vanilla):
                for k, v in dev.items():
                    m.setdefault(k, []).append(v)
                if seed == seeds[0]:
                    res.flops.append(rep.relative_flops)
                    res.achieved.append(rep.achieved_ratio)
                    if target.views > 1:
                        res.primary_kept.append(primary_kept(rep, target.views))
                if progress is not None:
                    progress.update(1)
        per_seed.append(m)
    res.metrics = {k: [statistics.mean(vals) for vals in zip(*(m[k] for m in per_seed), strict=True)]
                   for k in per_seed[0]}
    return res


# ---- paired statistics --------------------------------------------------------------------------
def sign_test(diff: np.ndarray) -> float:
    """Two-sided exact sign test p-value of the non-zero differences (ties dropped)."""
    pos, neg = int((diff > 0).sum()), int((diff < 0).sum())
    n = pos + neg
    if n == 0:
        return 1.0
    k = min(pos, neg)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n
    return min(1.0, 2 * tail)


def bootstrap_interval(sums: np.ndarray, counts: np.ndarray, samples: int = 10000,
                       seed: int = 0) -> tuple[float, float]:
    """95 % percentile bootstrap interval of a mean per pair, whole episodes resampled (``sums``: each
    episode's summed differences, ``counts``: its pairs)."""
    rng = np.random.default_rng(seed)
    pick = rng.integers(0, len(sums), (samples, len(sums)))
    means = sums[pick].sum(1) / counts[pick].sum(1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


@dataclass
class Paired:
    metric: str
    a: str
    b: str
    mean_diff: float  # mean of (a - b) per pair, oriented so > 0 means a is better
    interval: tuple[float, float]  # episodes resampled
    wins: int  # episodes whose mean difference favours a
    losses: int
    p: float  # sign test over the episodes


def paired(a: Result, b: Result, metric: str) -> Paired:
    """``a`` against ``b`` on the same pairs, episode by episode; positive differences favour ``a``.
    Refused: rows not on the same episodes (their ``lengths`` differ), or saved without them."""
    if not a.lengths or a.lengths != b.lengths or sum(a.lengths) != len(a.metrics[metric]) \
            or len(a.metrics[metric]) != len(b.metrics[metric]):
        raise ValueError(f"{a.setting.label} {a.ranker} and {b.ranker} are not on the same scored episodes "
                         f"({len(a.metrics[metric])} pairs in {a.lengths or '?'} against {len(b.metrics[metric])} "
                         f"in {b.lengths or '?'}); rerun both into a new --out")
    sign = 1.0 if METRICS[metric][1] else -1.0
    diff = sign * (np.asarray(a.metrics[metric]) - np.asarray(b.metrics[metric]))
    counts = np.asarray([n for n in a.lengths if n > 0])
    sums = np.asarray([d.sum() for d in np.split(diff, np.cumsum(a.lengths)[:-1]) if len(d)])
    per_episode = sums / counts
    return Paired(metric, a.ranker, b.ranker, float(diff.mean()), bootstrap_interval(sums, counts),
                  int((per_episode > 0).sum()), int((per_episode < 0).sum()), sign_test(per_episode))


def best_proxy(results: Sequence[Result], metric: str, exclude: Sequence[str]) -> Result:
    """The proxy ranker with the best mean ``metric`` among ``results``."""
    better = max if METRICS[metric][1] else min
    pool = [r for r in results if r.ranker not in exclude]
    return better(pool, key=lambda r: r.mean(metric))


# ---- tables -------------------------------------------------------------------------------------
def fidelity_table(results: Sequence[Result], metrics: Sequence[str]) -> str:
    views = any(r.primary_kept for r in results)  # two-view policies: where the kept tokens lie
    head = ("| setting | ranker | pairs | compressed | rel. FLOPs | " + ("kept in view 0 | " if views else "")
            + " | ".join(METRICS[m][0] for m in metrics) + " |")
    lines = [head, "|" + "---|" * (5 + views + len(metrics))]
    for r in results:
        vals = " | ".join(f"{r.mean(m):.4f} ± {r.sd(m):.4f}" for m in metrics)
        if views:
            shares = [v for v in r.primary_kept if not math.isnan(v)]
            vals = (f"{statistics.mean(shares):.3f}" if shares else "--") + " | " + vals
        comp = (f"{statistics.mean(r.achieved):.3f} ± {statistics.pstdev(r.achieved):.3f}"
                if r.setting.policy == "jnd_threshold" else f"{statistics.mean(r.achieved):.3f}")
        seeds = f" ({r.seeds} seeds)" if r.seeds > 1 else ""
        lines.append(f"| {r.setting.label} | {r.ranker}{seeds} | {len(r.flops)} | {comp} | "
                     f"{statistics.mean(r.flops):.3f} | {vals} |")
    return "\n".join(lines)


def paired_table(rows: Sequence[tuple[str, Paired]]) -> str:
    lines = ["| setting | metric | row | against | mean gain per pair (95 % CI, episodes resampled) | "
             "episodes better / worse | sign test p (episodes) |",
             "|---|---|---|---|---|---|---|"]
    for label, p in rows:
        lines.append(f"| {label} | {METRICS[p.metric][0]} | {p.a} | {p.b} | {p.mean_diff:+.4f} "
                     f"({p.interval[0]:+.4f}, {p.interval[1]:+.4f}) | {p.wins} / {p.losses} | {p.p:.3g} |")
    return "\n".join(lines)


def estimator_digest(path: str | Path) -> str:
    """The estimator's weights digest (a file, or the weights of a ``save_pretrained`` directory): a file
    retrained in place is another measurement."""
    from jnd_patch.estimators.io import WEIGHTS_NAME
    from jnd_patch.libero.records import file_digest

    p = Path(path)
    return file_digest(p / WEIGHTS_NAME if p.is_dir() else p)


def _same(value) -> str:
    return json.dumps(value, sort_keys=True, default=str)


def check_measured_alike(saved: dict, now: dict, path: str | Path, keys: Sequence[str] | None = None) -> None:
    """Refuse rows of ``path`` measured otherwise than this run (``keys`` of the metas, default all of
    ``now``'s): other episodes, pairs, stride, policy or estimator file content."""
    diffs = [k for k in (keys or sorted(now)) if _same(saved.get(k)) != _same(now.get(k))]
    if diffs:
        shown = "; ".join(f"{k}: {_same(saved.get(k))[:80]} there, {_same(now.get(k))[:80]} now" for k in diffs)
        raise SystemExit(f"{path} holds rows measured otherwise ({shown}): pass a new --out, or the flags it was "
                         "measured with")


def resume(path: str | Path, meta: dict) -> list[Result]:
    """The rows already in ``path`` (none if it does not exist), if measured as ``meta`` says."""
    if not Path(path).exists():
        return []
    saved, rows = load(path)
    check_measured_alike(saved, meta, path)
    return rows


def save(results: Sequence[Result], path: str | Path, meta: dict) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps({"meta": meta, "results": [r.to_dict() for r in results]}))


def load(path: str | Path) -> tuple[dict, list[Result]]:
    data = json.loads(Path(path).read_text())
    out = []
    for r in data["results"]:
        setting = Setting(r["policy"], r["ratio"], tuple(sorted((k, tuple(v) if isinstance(v, list) else v)
                                                                for k, v in r["options"].items())))
        out.append(Result(setting, r["ranker"], r["metrics"], r["flops"], r["achieved"], r["seeds"],
                          r.get("primary_kept", []), r.get("lengths", [])))
    return data["meta"], out
