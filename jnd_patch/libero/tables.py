"""Merge episode records into the paper's tables (Tables I-III): JSON rows and Markdown.

One table per model; one row per setting (policy, ratio, ranker), grouped like the paper:
vanilla first, then one block per (policy, ratio). Columns: success per suite and their
mean, the difference to the ``vla_cache`` row of the same block (the paper's baseline),
decoder-prefill FLOPs and relative FLOPs (mean over queries), mean query latency and its
difference to vanilla, control frequency (``chunk * 1000 / latency``) and the achieved
reuse / prune ratio (mean over queries, first full step of each episode included).
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

from . import protocol
from .metrics import TIMING_NAMES
from .records import read_records

BASELINE_RANKER = "vla_cache"
TINY_WARNING = (
    "**Tiny random stand-in model: its success rate means nothing** (random weights); "
    "the point is the pipeline and the efficiency numbers."
)
_BLOCK_NAMES = {"none": "Vanilla", "soft": "Soft adaptive KV cache", "strict_guarded": "KV cache reuse",
                "budgeted": "Token pruning"}


def _mean(values: list[float]) -> float:
    vals = [v for v in values if v is not None and not math.isnan(v)]
    return sum(vals) / len(vals) if vals else float("nan")


def _suites(records: list[dict[str, Any]]) -> list[str]:
    present = {r["suite"] for r in records}
    return [s for s in protocol.SUITES if s in present]


def summarize(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (model, policy, ratio, ranker), with the tables' numbers."""
    groups: dict[tuple, list[dict[str, Any]]] = defaultdict(list)
    for r in records:
        groups[(r["model"], r["policy"], float(r["ratio"]), r["ranker"])].append(r)
    rows = []
    for (model, policy, ratio, ranker), recs in groups.items():
        success = {}
        for suite in _suites(recs):
            s = [bool(r["success"]) for r in recs if r["suite"] == suite]
            success[suite] = 100.0 * sum(s) / len(s)
        latency = [v for r in recs for v in r["latency_ms"]]
        chunk = recs[0]["chunk"]
        mean_latency = _mean(latency)
        rows.append({
            "model": model, "family": recs[0]["family"], "random_weights": any(r["random_weights"] for r in recs),
            "policy": policy, "ratio": ratio, "ranker": ranker,
            "success": success, "episodes": {s: sum(r["suite"] == s for r in recs) for s in success},
            "accuracy": _mean(list(success.values())),
            "errors": sum(r["error"] is not None for r in recs),
            "queries": len(latency),
            "tflops": _mean([v for r in recs for v in r["flops"]]) / 1e12,
            "relative_flops": _mean([v for r in recs for v in r["relative_flops"]]),
            "latency_ms": mean_latency,
            "frequency_hz": chunk * 1000.0 / mean_latency if mean_latency > 0 else float("nan"),
            "achieved_ratio": _mean([v for r in recs for v in r["achieved"]]),
            "timing": sorted({r["timing"] for r in recs}),
            "devices": sorted({r["device"] for r in recs}),
            "max_steps": sorted({r["max_steps"] or 0 for r in recs}),
            "chunk": chunk,
        })
    _add_deltas(rows)
    order = {p: i for i, p in enumerate(_BLOCK_NAMES)}
    rows.sort(key=lambda r: (r["model"], order.get(r["policy"], 9), r["ratio"], r["ranker"] != BASELINE_RANKER,
                             r["ranker"]))
    return rows


def _add_deltas(rows: list[dict[str, Any]]) -> None:
    by_key = {(r["model"], r["policy"], r["ratio"], r["ranker"]): r for r in rows}
    for r in rows:
        vanilla = by_key.get((r["model"], "none", 0.0, "-"))
        base = by_key.get((r["model"], r["policy"], r["ratio"], BASELINE_RANKER))
        r["delta_latency_ms"] = r["latency_ms"] - vanilla["latency_ms"] if vanilla and r is not vanilla else None
        same_suites = base is not None and base["success"].keys() == r["success"].keys()
        r["delta_accuracy"] = r["accuracy"] - base["accuracy"] if same_suites and r["policy"] != "none" else None


def _fmt(v: float | None, spec: str, signed: bool = False) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "--"
    return format(v, ("+" if signed else "") + spec)


def markdown(rows: list[dict[str, Any]]) -> str:
    """The tables in the paper's layout, one per model, with what to read them by."""
    out = []
    for model in sorted({r["model"] for r in rows}):
        mrows = [r for r in rows if r["model"] == model]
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
        head = ["Method", *[protocol.SUITES[s].label for s in suites], "Acc.(%)", "ΔAcc.", "FLOPs(T)",
                "Rel. FLOPs(%)", "Latency(ms)", "ΔLatency(ms)", "Freq.(Hz)", "Achieved ratio(%)", "Episodes",
                "Errors"]
        out.append("| " + " | ".join(head) + " |")
        out.append("|" + "---|" * len(head))
        block = None
        for r in mrows:
            this = (r["policy"], r["ratio"])
            if this != block:
                block = this
                name = _BLOCK_NAMES.get(r["policy"], r["policy"])
                title = name if r["policy"] == "none" else f"{name} ({r['policy']}), ratio = {100 * r['ratio']:g}%"
                out.append(f"| *{title}* |" + " |" * (len(head) - 1))
            method = "Vanilla" if r["policy"] == "none" else r["ranker"]
            cells = [method, *[_fmt(r["success"].get(s), ".2f") for s in suites], _fmt(r["accuracy"], ".2f"),
                     _fmt(r["delta_accuracy"], ".2f", True), _fmt(r["tflops"], ".4g"),
                     _fmt(100 * r["relative_flops"], ".2f"), _fmt(r["latency_ms"], ".2f"),
                     _fmt(r["delta_latency_ms"], ".2f", True), _fmt(r["frequency_hz"], ".2f"),
                     _fmt(100 * r["achieved_ratio"], ".1f"), str(sum(r["episodes"].values())), str(r["errors"])]
            out.append("| " + " | ".join(cells) + " |")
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
