"""Paired closed-loop comparisons: rows that ran the same (suite, task, trial) episodes, compared episode by episode.

Every setting runs the same initial states, so two rows are paired data: an episode both solved or
both failed says nothing about which is better, only the discordant ones do. Comparing the two
success rates as if independent would waste that pairing (and overstate the noise). Per row this
page gives the success k/n with its Wilson interval, the efficiency columns, and two comparisons:
the row against vanilla, and a ``jnd`` row against the best other ranker at the same policy and
ratio. Each comparison: the discordant counts, the exact McNemar p, the success difference with
Newcombe's (1998, method 10) hybrid score interval, and the number of paired episodes. A second
table compares each ``jnd`` row with every proxy ranker at its policy and ratio, not only the best.

Rows are the tables' rows: (model, policy, ratio, ranker, ``row_id``); the record's ``row_id``
alone names the settings around the policy (dtype, device, options...), not the policy. Vanilla
and the proxies are matched like ``tables``: same model and ``base_id`` (dtype, device, step
limit, seed), the proxies also the same patch options. Episodes one row has and the other lacks
are reported, never dropped silently. Interrupted episodes are left out (as ``tables.summarize``);
an episode with an error is a failure (``run`` records ``success`` false for it, and so does this).

    python -m jnd_patch.libero.paired --out runs/a --out runs/b --markdown docs/results/closed-loop.md
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import statistics
import sys
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

from .. import pages
from ..errors import JNDPatchError
from .records import EPISODE_GLOB, Episode, episode, missing_shards, newest_per_episode, read_records
from .tables import wilson_interval

VANILLA = "none"
JND = "jnd"
Z95 = 1.96
TITLE = "LIBERO closed loop: success with paired comparisons"
SHOW_MISSING = 10  # episodes named per warning line; the count is always complete



# ---- statistics (pure) ----------------------------------------------------------------------
def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p: under "no difference" each discordant pair goes either way with
    probability 1/2, so ``p = min(1, 2 P(X <= min(b, c)))`` with ``X ~ Bin(b + c, 1/2)``; 1 without
    discordant pairs. Exact fractions, so small counts give the hand-computed value."""
    if b < 0 or c < 0:
        raise JNDPatchError(f"McNemar: discordant counts must be >= 0, got b={b}, c={c}")
    m = b + c
    if m == 0:
        return 1.0
    tail = Fraction(sum(math.comb(m, i) for i in range(min(b, c) + 1)), 2**m)
    return float(min(Fraction(1), 2 * tail))


def smallest_significant_difference(discordant: int, alpha: float = 0.05) -> int | None:
    """The smallest ``|b - c|`` with ``b + c = discordant`` that gives McNemar p < alpha (None: none
    can), i.e. how many more episodes one setting must win before a row can show a difference."""
    for low in range(discordant // 2, -1, -1):
        if mcnemar_exact(low, discordant - low) < alpha:
            return discordant - 2 * low
    return None


def paired_phi(a: int, b: int, c: int, d: int) -> float:
    """Newcombe's (1998) estimate of the correlation of the two outcomes in the paired 2x2 table.

    ``a`` both succeed, ``b`` only the first, ``c`` only the second, ``d`` neither. The phi
    coefficient ``(ad - bc) / sqrt(product of the margins)``, with Newcombe's correction: a
    positive ``ad - bc`` is lessened by ``n / 2`` (to 0 at most), which keeps a table without
    discordant pairs from giving a zero-width interval. 0 where phi is undefined (a margin is 0:
    one setting solved all or none of the episodes).
    """
    n = a + b + c + d
    margins = (a + b) * (c + d) * (a + c) * (b + d)
    if margins == 0:
        return 0.0
    cross = a * d - b * c
    if cross > n / 2:
        cross -= n / 2
    elif cross >= 0:
        cross = 0
    return cross / math.sqrt(margins)


def newcombe_interval(a: int, b: int, c: int, d: int, z: float = Z95) -> tuple[float, float]:
    """Interval for the paired difference ``p1 - p2 = (b - c) / n`` of success rates (fractions).

    Newcombe's hybrid score interval (Newcombe 1998, Stat. Med. 17:2635, method 10; "square and
    add"): the Wilson intervals ``(l1, u1)``, ``(l2, u2)`` of the two rates combined with their
    correlation ``phi`` (``paired_phi``)::

        lower = diff - sqrt((p1 - l1)^2 - 2 phi (p1 - l1)(u2 - p2) + (u2 - p2)^2)
        upper = diff + sqrt((u1 - p1)^2 - 2 phi (u1 - p1)(p2 - l2) + (p2 - l2)^2)

    Unlike the Wald interval it stays inside [-1, 1] and keeps a width with no or only
    discordant pairs. (nan, nan) without episodes.
    """
    n = a + b + c + d
    if n == 0:
        return math.nan, math.nan
    p1, p2 = (a + b) / n, (a + c) / n
    l1, u1 = (v / 100.0 for v in wilson_interval(a + b, n, z))
    l2, u2 = (v / 100.0 for v in wilson_interval(a + c, n, z))
    phi = paired_phi(a, b, c, d)
    diff = (b - c) / n
    low = math.sqrt(max(0.0, (p1 - l1) ** 2 - 2 * phi * (p1 - l1) * (u2 - p2) + (u2 - p2) ** 2))
    high = math.sqrt(max(0.0, (u1 - p1) ** 2 - 2 * phi * (u1 - p1) * (p2 - l2) + (p2 - l2) ** 2))
    return max(-1.0, diff - low), min(1.0, diff + high)


# ---- rows and pairing -----------------------------------------------------------------------
@dataclass(frozen=True, order=True)
class RowKey:
    """One row of the tables: what ``tables.summarize`` groups by."""

    model: str
    policy: str
    ratio: float
    ranker: str
    row_id: str | None

    @property
    def label(self) -> str:
        """The rollout's setting label (``run.Setting.label``): ``vanilla`` or ``budgeted_0.875_jnd``."""
        return "vanilla" if self.policy == VANILLA else f"{self.policy}_{self.ratio:g}_{self.ranker}"


def row_key(record: dict[str, Any]) -> RowKey:
    return RowKey(record["model"], record["policy"], float(record["ratio"]), record["ranker"], record.get("row_id"))


def succeeded(record: dict[str, Any]) -> bool:
    """An episode with an error is a failure (``run`` already records it so; kept explicit here)."""
    return bool(record["success"]) and record.get("error") is None


@dataclass(frozen=True)
class RowEpisodes:
    """A row's finished episodes, one record each, and what was left out of them."""

    key: RowKey
    records: dict[Episode, dict[str, Any]]
    duplicates: tuple[Episode, ...]  # episodes with several records (another estimator file): the newest is used
    interrupted: int  # interrupted records left out (a resumed run reruns them)

    @property
    def successes(self) -> int:
        return sum(succeeded(r) for r in self.records.values())

    @property
    def n(self) -> int:
        return len(self.records)

    @property
    def rate(self) -> float:
        return self.successes / self.n if self.n else math.nan

    @property
    def base_id(self) -> str | None:
        return next((r.get("base_id") for r in self.records.values()), None)

    @property
    def options(self) -> str:
        first = next(iter(self.records.values()), {})
        return json.dumps((first.get("setting") or {}).get("options"), sort_keys=True)


def row_episodes(records: Iterable[dict[str, Any]], row: RowKey) -> RowEpisodes:
    """The records of ``row``, one per episode (``records.newest_per_episode``)."""
    return RowEpisodes(row, *newest_per_episode([r for r in records if row_key(r) == row]))


def group_rows(records: Sequence[dict[str, Any]]) -> dict[RowKey, RowEpisodes]:
    """Every row of ``records``, in key order."""
    by_row: dict[RowKey, list[dict[str, Any]]] = defaultdict(list)
    for r in records:
        by_row[row_key(r)].append(r)
    return {k: row_episodes(v, k) for k, v in sorted(by_row.items(), key=lambda kv: _sort_key(kv[0]))}


@dataclass(frozen=True)
class Pairing:
    """Two rows on the episodes both finished, and the episodes only one of them has."""

    row_a: RowKey
    row_b: RowKey
    episodes: tuple[Episode, ...]
    success_a: tuple[bool, ...]
    success_b: tuple[bool, ...]
    missing_from_b: tuple[Episode, ...]  # row_a has them, row_b does not
    missing_from_a: tuple[Episode, ...]  # row_b has them, row_a does not

    @property
    def n(self) -> int:
        return len(self.episodes)

    @property
    def missing(self) -> tuple[Episode, ...]:
        """Every episode left unpaired (in one row only)."""
        return tuple(sorted(self.missing_from_a + self.missing_from_b))

    @property
    def table(self) -> tuple[int, int, int, int]:
        """``(a, b, c, d)``: both succeed, only row_a, only row_b, neither."""
        pairs = list(zip(self.success_a, self.success_b, strict=True))
        return (sum(x and y for x, y in pairs), sum(x and not y for x, y in pairs),
                sum(y and not x for x, y in pairs), sum(not (x or y) for x, y in pairs))


def _pair(ea: RowEpisodes, eb: RowEpisodes) -> Pairing:
    shared = tuple(sorted(ea.records.keys() & eb.records.keys()))
    return Pairing(ea.key, eb.key, shared, tuple(succeeded(ea.records[e]) for e in shared),
                   tuple(succeeded(eb.records[e]) for e in shared),
                   tuple(sorted(ea.records.keys() - eb.records.keys())),
                   tuple(sorted(eb.records.keys() - ea.records.keys())))


def pair(records: Sequence[dict[str, Any]], row_a: RowKey, row_b: RowKey) -> Pairing:
    """``row_a`` and ``row_b`` on their shared episodes; the others come back in ``missing_from_*``."""
    return _pair(row_episodes(records, row_a), row_episodes(records, row_b))


@dataclass(frozen=True)
class Comparison:
    """Row a against row b on their paired episodes (differences a - b, fractions)."""

    a_only: int
    b_only: int
    n: int
    p_value: float
    difference: float
    interval: tuple[float, float]


def compare(pairing: Pairing) -> Comparison:
    a, b, c, d = pairing.table
    n = a + b + c + d
    return Comparison(b, c, n, mcnemar_exact(b, c), (b - c) / n if n else math.nan, newcombe_interval(a, b, c, d))


# ---- the page -------------------------------------------------------------------------------
def _sort_key(k: RowKey) -> tuple:
    """Vanilla first, then policy, ratio, ranker (and row id, for rows of one setting run twice)."""
    return k.model, k.policy != VANILLA, k.policy, k.ratio, k.ranker, k.row_id or ""


def vanilla_for(rows: dict[RowKey, RowEpisodes], row: RowKey) -> RowKey | None:
    """The vanilla row of the same model, dtype, device, step limit and seed (``base_id``)."""
    if row.policy == VANILLA:
        return None
    base = rows[row].base_id
    return next((k for k, e in rows.items() if k.model == row.model and k.policy == VANILLA and e.base_id == base),
                None)


def proxies(rows: dict[RowKey, RowEpisodes], row: RowKey) -> list[RowKey]:
    """For a ``jnd`` row, the non-jnd rankers' rows at the same model, policy, ratio, base settings and
    patch options, by ranker name; none for other rows."""
    if row.policy == VANILLA or row.ranker != JND:
        return []
    me = rows[row]
    return sorted((k for k, e in rows.items() if k.model == row.model and k.policy == row.policy
                   and k.ratio == row.ratio and k.ranker != JND and e.n and e.base_id == me.base_id
                   and e.options == me.options), key=lambda k: (k.ranker, k.row_id or ""))


def best_proxy(rows: dict[RowKey, RowEpisodes], row: RowKey) -> RowKey | None:
    """For a ``jnd`` row, the proxy with the highest success rate (ties: more episodes, then the
    ranker's name). Post hoc."""
    cands = proxies(rows, row)
    if not cands:
        return None
    return min(cands, key=lambda k: (-rows[k].rate, -rows[k].n, k.ranker, k.row_id or ""))


def _mean(values: Iterable[float | None]) -> float:
    vals = [v for v in values if v is not None and not math.isnan(v)]
    return sum(vals) / len(vals) if vals else math.nan


def _median(values: Iterable[float | None]) -> float:
    """The median: a row's typical episode cost, robust to an episode whose process was paused."""
    vals = [v for v in values if v is not None and not math.isnan(v)]
    return statistics.median(vals) if vals else math.nan


def _per_query(e: RowEpisodes, field: str) -> float:
    """Mean over every query of the row's episodes (as ``tables``)."""
    return _mean(v for r in e.records.values() for v in r.get(field) or [])


def _num(v: float, spec: str) -> str:
    return "--" if v is None or math.isnan(v) else format(v, spec)


def _p(p: float) -> str:
    return "<0.0001" if p < 1e-4 else f"{p:.2g}"


def _episode_names(eps: Sequence[Episode]) -> str:
    names = [f"{s}/{t}/{k}" for s, t, k in eps[:SHOW_MISSING]]
    more = len(eps) - SHOW_MISSING
    return ", ".join(names) + (f" and {more} more" if more > 0 else "")


def _comparison_cells(c: Comparison | None) -> list[str]:
    if c is None:
        return ["--"] * 4
    if c.n == 0:
        return ["--", "--", "--", "0"]
    lo, hi = c.interval
    return [f"{c.a_only} / {c.b_only}", _p(c.p_value), f"{100 * c.difference:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]",
            str(c.n)]


def _missing_warning(p: Pairing, name_a: str, name_b: str) -> list[str]:
    out = []
    if p.missing_from_b:
        out.append(f"{name_a} vs {name_b}: {len(p.missing_from_b)} episode(s) of {name_a} missing from {name_b}, "
                   f"left unpaired: {_episode_names(p.missing_from_b)}")
    if p.missing_from_a:
        out.append(f"{name_a} vs {name_b}: {len(p.missing_from_a)} episode(s) of {name_b} missing from {name_a}, "
                   f"left unpaired: {_episode_names(p.missing_from_a)}")
    return out


def _compare_rows(e: RowEpisodes, other: RowEpisodes, name: str, other_name: str, warns: list[str],
                  paired_n: list[int]) -> Comparison:
    """``e`` against ``other`` on the episodes both ran; the episodes only one ran are warned about in
    ``warns``, the paired count goes to ``paired_n``."""
    p = _pair(e, other)
    warns.extend(_missing_warning(p, name, other_name))
    paired_n.append(p.n)
    return compare(p)


def _every_proxy_lines(rows: dict[RowKey, RowEpisodes], names: dict[RowKey, str], warns: list[str]) -> list[str]:
    """One table line per (``jnd`` row, proxy): the comparison the best-proxy column makes, with every one
    (a goal such as "beats every proxy" is read here); episodes only one side ran go to ``warns``."""
    lines = []
    for k in sorted(rows, key=_sort_key):
        for proxy in proxies(rows, k):
            e = rows[proxy]
            cells = _comparison_cells(_compare_rows(rows[k], e, names[k], names[proxy], warns, []))
            lines.append(f"| {names[k]} | {names[proxy]} | {e.successes}/{e.n} | " + " | ".join(cells) + " |")
    return lines


def _model_pairs_lines(rows: dict[RowKey, RowEpisodes], names: dict[RowKey, str], warns: list[str]) -> list[str]:
    """One table line per setting label that two models both ran (the later-named model against the
    earlier): a policy against its fine-tuned successor, episode by episode (e.g. vanilla of a DAgger
    round against the policy it started from). Rows pair by label and patch options (row ids differ
    between checkpoints: they hold the weights' digest), then by row id where that leaves several.
    Episodes only one model ran, and a label ran with other options only, go to ``warns``."""
    models = sorted({k.model for k in rows})
    lines = []
    for i, first in enumerate(models):
        for second in models[i + 1:]:
            for k in sorted((k for k in rows if k.model == second), key=_sort_key):
                label = [o for o in rows if o.model == first and o.label == k.label]
                same = [o for o in label if rows[o].options == rows[k].options]
                if len(same) > 1:  # several settings with these options (e.g. seeds): the same row id
                    same = [o for o in same if o.row_id == k.row_id]
                if label and not same:
                    warns.append(f"{second}: {names[k]} not compared with {first}: {first} ran {k.label} with "
                                 f"other patch options or settings only")
                for o in same[:1]:
                    name, other = f"{second}: {names[k]}", f"{first}: {names[o]}"
                    cells = _comparison_cells(_compare_rows(rows[k], rows[o], name, other, warns, []))
                    lines.append(f"| {names[k]} | {second} | {first} | {rows[k].successes}/{rows[k].n} | "
                                 f"{rows[o].successes}/{rows[o].n} | " + " | ".join(cells) + " |")
    return lines


def row_names(rows: dict[RowKey, RowEpisodes]) -> dict[RowKey, str]:
    """The rows' names on the page: labels, tagged ``label [row_id]`` where one label of a model has
    several settings."""
    seen: dict[tuple[str, str], int] = defaultdict(int)
    for k in rows:
        seen[(k.model, k.label)] += 1
    return {k: f"{k.label} [{k.row_id}]" if seen[(k.model, k.label)] > 1 and k.row_id else k.label for k in rows}


def reading_notes(n_paired: int) -> str:
    """The fixed paragraph under a table: the tests, and what a row can and cannot show."""
    floor = smallest_significant_difference(6)
    at20 = smallest_significant_difference(20)
    scale = (f" With {n_paired} paired episodes that is {100 * floor / n_paired:.1f} percentage points at the "
             "least." if n_paired else "")
    return (
        "How to read the comparisons. Each row is compared with vanilla and, for a `jnd` row, with the best proxy "
        "ranker at the same policy and ratio, on the episodes (suite, task, trial) that both ran. b / c: episodes "
        "only the row solved / only the other solved. p: exact two-sided McNemar test (binomial test of b against "
        "Bin(b + c, 1/2)). Δ: success difference, row minus the other, in percentage points, with the 95 % "
        "hybrid score interval of Newcombe (1998, method 10: the Wilson intervals of both rates combined with "
        "their phi correlation, phi corrected as Newcombe does). The row's own 95 % interval is the Wilson score "
        "interval. Episodes with an error count as failures; interrupted episodes are left out.\n\n"
        "McNemar tests whether the two settings differ on these episodes: the episodes both solved or both failed "
        f"carry no information, only the discordant ones do. No difference below {floor} episodes can reach "
        f"p < 0.05, and {floor} only when the settings disagree on no other episode; when they disagree on m "
        f"episodes the difference must reach roughly 2·√m episodes (e.g. {at20} of 20).{scale} A row with "
        "p ≥ 0.05 is not evidence that the settings are equal: the interval says how large a difference these "
        "episodes cannot rule out. The p values are not corrected for the number of rows. The best proxy is "
        "chosen post hoc (the non-jnd ranker with the highest success rate over its own episodes at that policy "
        "and ratio), which favours the proxy: a `jnd` row ahead of it is conservative, one behind it overstates "
        "the gap."
    )


def closed_loop_markdown(records: Sequence[dict[str, Any]], warnings: Sequence[str] = ()) -> tuple[str, list[str]]:
    """The closed-loop table(s), one per model, and the page's warnings (on the page too; ``warnings``:
    more of them, e.g. missing shard files, put at the top)."""
    rows = group_rows(records)
    names = row_names(rows)
    out: list[str] = ["**Warnings:**", "", *[f"- warning: {w}" for w in warnings], ""] if warnings else []
    all_warnings: list[str] = list(warnings)
    head = ["Row", "Success", "95% CI (Wilson, %)", "Rel. FLOPs (%)", "Achieved ratio (%)", "Latency (ms)",
            "Wall (s / episode, median)", "Errors", "vs vanilla: b / c", "p (McNemar)", "Δ (pp) [95% CI, Newcombe]",
            "Paired", "Best proxy", "vs proxy: b / c", "p (McNemar)", "Δ (pp) [95% CI, Newcombe]", "Paired"]
    for model in sorted({k.model for k in rows}):
        mrows = {k: e for k, e in rows.items() if k.model == model}
        lines, warns, paired_n = [], [], []
        for k, e in mrows.items():
            name = names[k]
            if e.duplicates:
                warns.append(f"{name}: {len(e.duplicates)} episode(s) recorded more than once (another estimator "
                             f"file?); the newest record is used: {_episode_names(e.duplicates)}")
            if e.interrupted:
                warns.append(f"{name}: {e.interrupted} interrupted episode(s) left out (a resumed run reruns them)")
            vs_vanilla = vs_proxy = None
            v = vanilla_for(mrows, k)
            if v is not None:
                vs_vanilla = _compare_rows(e, mrows[v], name, names[v], warns, paired_n)
            elif k.policy != VANILLA:
                warns.append(f"{name}: no vanilla row with the same dtype, device, step limit and seed to pair with")
            proxy = best_proxy(mrows, k)
            if proxy is not None:
                vs_proxy = _compare_rows(e, mrows[proxy], name, names[proxy], warns, paired_n)
            elif k.ranker == JND and k.policy != VANILLA:
                warns.append(f"{name}: no other ranker at this policy and ratio to compare with")
            lo, hi = wilson_interval(e.successes, e.n)
            cells = [name, f"{e.successes}/{e.n} ({_num(100 * e.rate, '.1f')}%)",
                     "--" if math.isnan(lo) else f"{lo:.1f}-{hi:.1f}",
                     _num(100 * _per_query(e, "relative_flops"), ".1f"), _num(100 * _per_query(e, "achieved"), ".1f"),
                     _num(_per_query(e, "latency_ms"), ".1f"),
                     _num(_median(r.get("wall_s") for r in e.records.values()), ".1f"),
                     str(sum(r.get("error") is not None for r in e.records.values())),
                     *_comparison_cells(vs_vanilla), names[proxy] if proxy else "--", *_comparison_cells(vs_proxy)]
            lines.append("| " + " | ".join(cells) + " |")
        every = _every_proxy_lines(mrows, names, warns)
        cpus = sorted({r["cpu"] for e in mrows.values() for r in e.records.values() if r.get("cpu")})
        if len(cpus) > 1:
            warns.append(f"records of {len(cpus)} CPU models ({', '.join(cpus)}): an episode is bit-identical on "
                         "one CPU model only, so rows paired across them are two samples, not one")
        warns = list(dict.fromkeys(warns))  # the best proxy's pairing is warned about once
        out += [f"## {model}", ""]
        if warns:
            out += ["**Warnings:**", "", *[f"- warning: {w}" for w in warns], ""]
        out += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head), *lines, ""]
        if every:
            out += ["`jnd` against every proxy at the same policy and ratio, each on the episodes both ran:", "",
                    "| Row | Proxy | Proxy success | b / c | p (McNemar) | Δ (pp) [95% CI, Newcombe] | Paired |",
                    "|---|---|---|---|---|---|---|", *every, ""]
        out += [reading_notes(max(paired_n, default=0)), ""]
        tagged = [k for k in mrows if names[k] != k.label]
        if tagged:
            out.append("Settings of the tagged rows:")
            for k in tagged:
                first = next(iter(mrows[k].records.values()), {})
                setting = ", ".join(f"{a}={b}" for a, b in sorted((first.get("setting") or {}).items()))
                out.append(f"- [{k.row_id}] {k.label}: {setting}")
            out.append("")
        all_warnings += [f"{model}: {w}" for w in warns]
    warns = []
    across = _model_pairs_lines(rows, names, warns)
    if across:
        warns = list(dict.fromkeys(warns))
        out += ["## Models against each other", "",
                "Each setting that two models both ran, the later-named model against the earlier, on the episodes "
                "both ran; the tests are those above.", ""]
        if warns:
            out += ["**Warnings:**", "", *[f"- warning: {w}" for w in warns], ""]
        out += ["| Setting | Model | Against | Success | Its success | b / c | p (McNemar) | "
                "Δ (pp) [95% CI, Newcombe] | Paired |", "|---|---|---|---|---|---|---|---|---|", *across, ""]
        all_warnings += warns
    return "\n".join(out).rstrip() + "\n", all_warnings


def load(out_dirs: Sequence[str | Path]) -> list[dict[str, Any]]:
    """The records of several rollout directories; of one key in several, the newest (as ``read_records``)."""
    latest: dict[str, dict[str, Any]] = {}
    for d in out_dirs:
        if not any(Path(d).glob(EPISODE_GLOB)):
            raise JNDPatchError(f"--out {d}: no episodes*.jsonl there; run the rollouts with --out {d} first")
        for r in read_records(Path(d)):
            old = latest.get(r["key"])
            if old is None or r.get("time_ns", 0) >= old.get("time_ns", 0):
                latest[r["key"]] = r
    return list(latest.values())


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m jnd_patch.libero.paired", description=__doc__.split("\n")[0])
    p.add_argument("--out", action="extend", nargs="+", required=True, metavar="DIR",
                   help="rollout directories (their episodes*.jsonl); several: --out a --out b")
    p.add_argument("--markdown", default=None, metavar="PATH", help="write the page here (e.g. "
                   "docs/results/closed-loop.md) with its command, commit and machine")
    p.add_argument("--title", default=TITLE)
    args = p.parse_args(argv)
    try:
        recs = load(args.out)
    except JNDPatchError as exc:
        p.error(str(exc))
    shards = [f"{Path(d) / name} is missing (that shard has not run or wrote nothing yet)" for d in args.out
              for name in missing_shards(Path(d))]
    body, _ = closed_loop_markdown(recs, shards)
    argv = list(sys.argv[1:] if argv is None else argv)
    command = pages.relative(" ".join(["python -m jnd_patch.libero.paired", *(shlex.quote(a) for a in argv)]))
    if args.markdown:
        path = pages.write_page(args.markdown, args.title, body, command=command)
        print(path.read_text(), end="")
        print(f"page -> {args.markdown}")
    else:
        print(pages.relative(body), end="")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())


__all__ = ["Comparison", "Pairing", "RowEpisodes", "RowKey", "best_proxy", "closed_loop_markdown", "compare", "episode",
           "group_rows", "load", "main", "mcnemar_exact", "newcombe_interval", "pair", "paired_phi", "reading_notes",
           "row_episodes", "row_key", "row_names", "smallest_significant_difference", "succeeded", "vanilla_for"]
