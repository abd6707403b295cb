"""Merge episode records into the paper's tables (Tables I-III): JSON rows and Markdown.

One table per model; one row per setting (policy, ratio, ranker and the record's ``row_id``:
estimator template, patch options, dtype, device type, step limit, seed), grouped like the
paper: vanilla first, then one block per (policy, ratio). Rows that differ only in those
settings are tagged with their id and listed under the table, so a row never mixes them.
Columns: success per suite and their mean, the Wilson 95 % interval of the success rate over
all the row's episodes, the difference to the ``vla_cache`` row of the
same block (the paper's baseline), decoder-prefill FLOPs and relative FLOPs (mean over
queries), mean query latency and its difference to vanilla, control frequency
(``chunk * 1000 / latency``) and the achieved reuse / prune ratio (mean over queries, first
full step of each episode included; ``jnd_threshold`` rows, whose ratio varies step to step
below the cap their ``ratio`` sets, show "mean ± sd" over queries). Interrupted (Ctrl-C) episodes are left out of every
number and counted in their own column; a resumed run reruns them.
"""

from __future__ import annotations

import json
import math
import warnings
from collections import defaultdict
from pathlib import Path
from typing import Any

from . import protocol
from .metrics import TIMING_NAMES
from .records import episode, newest_per_episode, read_records

BASELINE_RANKER = "vla_cache"
TINY_WARNING = (
    "**Tiny random stand-in model: its success rate means nothing** (random weights); "
    "the point is the pipeline and the efficiency numbers."
)
_BLOCK_NAMES = {"none": "Vanilla", "soft": "Soft adaptive KV cache", "strict_guarded": "KV cache reuse",
                "jnd_threshold": "JND-threshold KV reuse", "budgeted": "Token pruning"}
VARIABLE_RATIO = frozenset({"jnd_threshold"})  # policies whose ratio is a cap, the achieved one varies


def _mean(values: list[float]) -> float:
    vals = [v for v in values if v is not None and not math.isnan(v)]
    return sum(vals) / len(vals) if vals else float("nan")


def _sd(values: list[float]) -> float:
    """Sample standard deviation (nan below two values)."""
    vals = [v for v in values if v is not None and not math.isnan(v)]
    if len(vals) < 2:
        return float("nan")
    mean = sum(vals) / len(vals)
    return math.sqrt(sum((v - mean) ** 2 for v in vals) / (len(vals) - 1))


def wilson_interval(successes: int, trials: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial success rate, in percent ((nan, nan) without trials)."""
    if trials <= 0:
        return float("nan"), float("nan")
    p = successes / trials
    centre = (p + z * z / (2 * trials)) / (1 + z * z / trials)
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / (1 + z * z / trials)
    return 100.0 * max(0.0, centre - half), 100.0 * min(1.0, centre + half)


def _suites(records: list[dict[str, Any]]) -> list[str]:
    present = {r["suite"] for r in records}
    return [s for s in protocol.SUITES if s in present]


def summarize(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (model, policy, ratio, ranker, row_id), with the tables' numbers."""
    groups: dict[tuple, list[dict[str, Any]]] = defaultdict(list)
    for r in records:
        groups[(r["model"], r["policy"], float(r["ratio"]), r["ranker"], r.get("row_id"))].append(r)
    rows = []
    for (model, policy, ratio, ranker, row_id), group in groups.items():
        kept, _, interrupted = newest_per_episode(group)  # the paired page's choice, so both count alike
        recs = [r for r in group if kept.get(episode(r)) is r]  # in record order, as the sums always ran
        success = {}
        for suite in _suites(recs):
            s = [bool(r["success"]) for r in recs if r["suite"] == suite]
            success[suite] = 100.0 * sum(s) / len(s)
        latency = [v for r in recs for v in r["latency_ms"]]
        chunk = group[0]["chunk"]
        wins = sum(bool(r["success"]) for r in recs)
        mean_latency = _mean(latency)
        rows.append({
            "model": model, "family": group[0]["family"], "tasks": _per_task(recs),
            "random_weights": any(r["random_weights"] for r in group),
            "policy": policy, "ratio": ratio, "ranker": ranker, "row_id": row_id,
            "base_id": group[0].get("base_id"), "setting": group[0].get("setting"),
            "success": success, "episodes": {s: sum(r["suite"] == s for r in recs) for s in success},
            "accuracy": _mean(list(success.values())),
            "successes": wins, "ci95": wilson_interval(wins, len(recs)),
            "errors": sum(r["error"] is not None for r in recs),
            "interrupted": interrupted,
            "queries": len(latency),
            "tflops": _mean([v for r in recs for v in r["flops"]]) / 1e12,
            "relative_flops": _mean([v for r in recs for v in r["relative_flops"]]),
            "latency_ms": mean_latency,
            "frequency_hz": chunk * 1000.0 / mean_latency if mean_latency > 0 else float("nan"),
            "achieved_ratio": _mean([v for r in recs for v in r["achieved"]]),
            "achieved_sd": _sd([v for r in recs for v in r["achieved"]]),
            "timing": sorted({r["timing"] for r in group}),
            "devices": sorted({r["device"] for r in group}),
            "max_steps": sorted({r["max_steps"] or 0 for r in group}),
            "chunk": chunk,
        })
        _warn_mixed_estimators(rows[-1], recs)
    _add_deltas(rows)
    order = {p: i for i, p in enumerate(_BLOCK_NAMES)}
    rows.sort(key=lambda r: (r["model"], order.get(r["policy"], 9), r["ratio"], r["ranker"] != BASELINE_RANKER,
                             r["ranker"], r["row_id"] or ""))
    return rows


def _per_task(recs: list[dict[str, Any]]) -> dict[str, list[int]]:
    """``"suite/task_id"`` -> [successes, episodes], in suite then task order."""
    out: dict[str, list[int]] = {}
    for r in sorted(recs, key=lambda r: (list(protocol.SUITES).index(r["suite"]), r["task_id"])):
        cell = out.setdefault(f"{r['suite']}/{r['task_id']}", [0, 0])
        cell[0] += bool(r["success"])
        cell[1] += 1
    return out


def per_task_markdown(rows: list[dict[str, Any]], tagged: bool) -> list[str]:
    """Successes / episodes per task and row (only where a model's rows span several tasks)."""
    tasks = list(dict.fromkeys(t for r in rows for t in r["tasks"]))
    if len(tasks) < 2:
        return []
    out = ["Per task (successes / episodes):", "", "| Method | " + " | ".join(tasks) + " |",
           "|" + "---|" * (len(tasks) + 1)]
    for r in rows:
        cells = [f"{r['tasks'][t][0]}/{r['tasks'][t][1]}" if t in r["tasks"] else "--" for t in tasks]
        out.append(f"| {_method(r, tagged)} ({r['policy']}, {_ratio_label(r)}) | " + " | ".join(cells) + " |")
    return [*out, ""]


def _warn_mixed_estimators(row: dict[str, Any], recs: list[dict[str, Any]]) -> None:
    """An estimator file retrained in place between episodes of one row: say so (use a new --out)."""
    by_suite: dict[str, set[str]] = defaultdict(set)
    for r in recs:
        sha = (r.get("fingerprint") or {}).get("estimator_sha256")
        if sha:
            by_suite[r["suite"]].add(sha)
    mixed = sorted(s for s, shas in by_suite.items() if len(shas) > 1)
    if mixed:
        warnings.warn(f"row {row['policy']} {row['ratio']:g} {row['ranker']} of {row['model']}: episodes of {mixed} "
                      "ran with different estimator files (same path, new content); rerun into a new --out",
                      stacklevel=3)


def row_warnings(rows: list[dict[str, Any]]) -> list[str]:
    """Rows with fewer episodes than the fullest row of their model (a shard or run not finished?)."""
    out = []
    for model in sorted({r["model"] for r in rows}):
        mrows = [r for r in rows if r["model"] == model]
        most = max(sum(r["episodes"].values()) for r in mrows)
        for r in mrows:
            n = sum(r["episodes"].values())
            if n < most:
                out.append(f"{model} {_method(r, tagged=True)} ({r['policy']}, ratio {r['ratio']:g}) has {n} "
                           f"episode(s), other rows up to {most}")
    return out


def _add_deltas(rows: list[dict[str, Any]]) -> None:
    """Vanilla and the vla_cache baseline are matched on the same dtype / device / limit / seed
    (``base_id``) and, for the baseline, the same patch options."""
    vanilla = {(r["model"], r["base_id"]): r for r in rows if r["policy"] == "none"}
    base = {(r["model"], r["policy"], r["ratio"], r["base_id"], _options(r)): r for r in rows
            if r["ranker"] == BASELINE_RANKER}
    for r in rows:
        v = vanilla.get((r["model"], r["base_id"]))
        b = base.get((r["model"], r["policy"], r["ratio"], r["base_id"], _options(r)))
        r["delta_latency_ms"] = r["latency_ms"] - v["latency_ms"] if v and r is not v else None
        same_suites = b is not None and b["success"].keys() == r["success"].keys()
        r["delta_accuracy"] = r["accuracy"] - b["accuracy"] if same_suites and r["policy"] != "none" else None


def _options(row: dict[str, Any]) -> str:
    return json.dumps((row.get("setting") or {}).get("options"), sort_keys=True)


def _tagged_models(rows: list[dict[str, Any]]) -> set[str]:
    """Models whose rows need a setting tag: one (policy, ratio, ranker) under several settings."""
    seen: dict[tuple, set] = defaultdict(set)
    for r in rows:
        seen[(r["model"], r["policy"], r["ratio"], r["ranker"])].add(r["row_id"])
    return {k[0] for k, ids in seen.items() if len(ids) > 1}


def _method(r: dict[str, Any], tagged: bool) -> str:
    name = "Vanilla" if r["policy"] == "none" else r["ranker"]
    return f"{name} [{r['row_id']}]" if tagged and r["row_id"] else name


def _fmt(v: float | None, spec: str, signed: bool = False) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "--"
    return format(v, ("+" if signed else "") + spec)


def _ratio_label(r: dict[str, Any]) -> str:
    """Block title: the asked-for ratio, or for a threshold policy the cap it sets."""
    if r["policy"] not in VARIABLE_RATIO:
        return f"ratio = {100 * r['ratio']:g}%"
    return "no cap" if r["ratio"] >= 1 else f"cap = {100 * r['ratio']:g}%"


def _achieved(r: dict[str, Any]) -> str:
    """Achieved ratio in percent; "mean ± sd" where it varies by design."""
    mean = _fmt(100 * r["achieved_ratio"], ".1f")
    if r["policy"] not in VARIABLE_RATIO or mean == "--":
        return mean
    sd = r.get("achieved_sd")
    return f"{mean} ± {_fmt(None if sd is None else 100 * sd, '.1f')}"


def _ci(ci: tuple[float, float]) -> str:
    return "--" if math.isnan(ci[0]) else f"{ci[0]:.1f}-{ci[1]:.1f}"


def markdown(rows: list[dict[str, Any]]) -> str:
    """The tables in the paper's layout, one per model, with what to read them by."""
    out = []
    tagged_models = _tagged_models(rows)
    for model in sorted({r["model"] for r in rows}):
        mrows = [r for r in rows if r["model"] == model]
        tagged = model in tagged_models
        suites = [s for s in protocol.SUITES if any(s in r["success"] for r in mrows)]
        timing = sorted({t for r in mrows for t in r["timing"]})
        out.append(f"### {model} ({mrows[0]['family']}) on LIBERO")
        out.append("")
        if any(r["random_weights"] for r in mrows):
            out += [TINY_WARNING, ""]
        limits = sorted({m for r in mrows for m in r["max_steps"]})
        notes = [f"Latency: mean per model query, {' / '.join(TIMING_NAMES.get(t, t) for t in timing)}",
                 f"devices {', '.join(sorted({d for r in mrows for d in r['devices']}))}",
                 "FLOPs: decoder prefill (VLA-Cache's formula), mean over queries",
                 f"Freq. = {mrows[0]['chunk']} action(s) per query x 1000 / latency"]
        if limits != [0]:
            notes.append(f"episodes cut at {', '.join(str(m) if m else 'suite limit' for m in limits)} policy steps")
        out += ["; ".join(notes) + ".", ""]
        head = ["Method", *[protocol.SUITES[s].label for s in suites], "Acc.(%)", "95% CI", "ΔAcc.", "FLOPs(T)",
                "Rel. FLOPs(%)", "Latency(ms)", "ΔLatency(ms)", "Freq.(Hz)", "Achieved ratio(%)", "Episodes",
                "Errors", "Interrupted"]
        out.append("| " + " | ".join(head) + " |")
        out.append("|" + "---|" * len(head))
        block = None
        for r in mrows:
            this = (r["policy"], r["ratio"])
            if this != block:
                block = this
                name = _BLOCK_NAMES.get(r["policy"], r["policy"])
                title = name if r["policy"] == "none" else f"{name} ({r['policy']}), {_ratio_label(r)}"
                out.append(f"| *{title}* |" + " |" * (len(head) - 1))
            cells = [_method(r, tagged), *[_fmt(r["success"].get(s), ".2f") for s in suites],
                     _fmt(r["accuracy"], ".2f"), _ci(r["ci95"]),
                     _fmt(r["delta_accuracy"], ".2f", True), _fmt(r["tflops"], ".4g"),
                     _fmt(100 * r["relative_flops"], ".2f"), _fmt(r["latency_ms"], ".2f"),
                     _fmt(r["delta_latency_ms"], ".2f", True), _fmt(r["frequency_hz"], ".2f"),
                     _achieved(r), str(sum(r["episodes"].values())), str(r["errors"]),
                     str(r["interrupted"])]
            out.append("| " + " | ".join(cells) + " |")
        out.append("")
        out += per_task_markdown(mrows, tagged)
        if tagged:
            out.append("Settings of the tagged rows:")
            for r in mrows:
                if r["row_id"]:
                    setting = ", ".join(f"{k}={v}" for k, v in sorted((r["setting"] or {}).items()))
                    out.append(f"- [{r['row_id']}] {_method(r, False)} ({r['policy']}, {r['ratio']:g}): {setting}")
            out.append("")
    return "\n".join(out)


def _finite(x: Any) -> Any:
    """NaN (no data) -> null, so results.json is standard JSON."""
    if isinstance(x, float) and math.isnan(x):
        return None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_finite(v) for v in x]
    return x


def write_results(out_dir: Path) -> tuple[list[dict[str, Any]], str]:
    """Merge every shard's records in ``out_dir`` into ``results.json`` and ``results.md``."""
    records = read_records(out_dir)
    rows = summarize(records)
    text = markdown(rows)
    out_dir = Path(out_dir)
    (out_dir / "results.json").write_text(json.dumps(_finite({"rows": rows, "episodes": len(records)}), indent=1))
    (out_dir / "results.md").write_text(text + "\n")
    return rows, text
