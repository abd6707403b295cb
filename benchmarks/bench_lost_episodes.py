"""Why a compressed row loses the episodes vanilla wins: open-loop deviation on those episodes' own states.

The open-loop tables score rankers on held-out demonstrations, the expert's states. A closed-loop
row can lose for reasons those tables do not see: the policy's own states, or a few large errors
at the grasp that a mean hides. This script takes a grid's records (``--records``, as
``python -m jnd_patch.libero.paired`` reads them) and splits the benchmark episodes vanilla won
into *lost* (the ``--lost`` row failed them) and *kept* (it succeeded too). It replays each
vanilla episode exactly (its actions' digest must equal the record's; an episode that does not,
e.g. recorded on another CPU model, is named and skipped), keeps every query's observation, and
scores each ranker of ``--settings`` on those states as ``bench_jnd.py`` does on demonstrations
(``fidelity.run``: a patched run's chunk against vanilla's on the same observation, stale state
from the patched run's own previous query).

Printed per group: the fidelity table, the worst query of each episode, the deviation split by
the phase vanilla is in (gripper open: reaching and grasping; closed: carrying), and ``jnd``
against every proxy on the same pairs (episode-level: sign test over episodes, bootstrap interval
resampling episodes). The states are the
benchmark's: this is a diagnosis of a result, never a place to choose a setting.

    python benchmarks/bench_lost_episodes.py --model checkpoints/bc-oft-object \\
        --records docs/results/records/closed-loop-oft --lost "budgeted_0.875_jnd [cb2c36d4d1]" \\
        --settings budgeted:0.875 budgeted:0.875:per_view_budget=True \\
        --rankers jnd fastv random vla_cache vla_pruner --frames out/lost-frames \\
        --markdown docs/results/lost-episodes-oft.md
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from bench_jnd import RANDOM_SEEDS, parse_setting
from fidelity import (
    GRIPPER_OPEN,
    Result,
    fidelity_table,
    paired,
    paired_table,
    run,
    vanilla_responses,
)
from results_page import add_markdown_argument, recorded

import jnd_patch
from jnd_patch.errors import JNDPatchError
from jnd_patch.libero import paired as closed_loop
from jnd_patch.training.data import SHARD_GLOB, ObservationSample, ShardWriter, describe_shards, list_shards, read_shard

Episode = tuple[str, int, int]  # (suite, task id, trial), as the records name one


def split_episodes(records: list[dict], lost_label: str) -> tuple[dict[str, list[Episode]], dict[Episode, dict]]:
    """The episodes vanilla won, split by the row ``lost_label`` (its name on the paired page, tagged
    ``label [row_id]`` where a label has several settings): ``lost`` (it failed them) and ``kept``
    (it won them too); only episodes both rows ran. Also vanilla's records."""
    rows = closed_loop.group_rows(records)
    names = closed_loop.row_names(rows)
    lost_rows = [k for k in rows if names[k] == lost_label]
    if not lost_rows:
        n = sum(k.label == lost_label for k in rows)  # a label several settings share is tagged on the page
        raise JNDPatchError(f"--lost {lost_label!r} names {n} rows of the records; pass one of "
                            f"{sorted(set(names.values()))} (a row's name on the paired page)")
    if len(lost_rows) > 1:  # row names are per model: records of several models
        raise JNDPatchError(f"--lost {lost_label!r} names a row of {len(lost_rows)} models "
                            f"({', '.join(sorted(k.model for k in lost_rows))}); pass --records of one model")
    row = lost_rows[0]
    vanilla_key = closed_loop.vanilla_for(rows, row)
    if vanilla_key is None:
        raise JNDPatchError(f"the records have no vanilla row of {row.model} to compare {lost_label} with")
    vanilla, other = rows[vanilla_key], rows[row]
    groups: dict[str, list[Episode]] = {"lost": [], "kept": []}
    for ep, rec in vanilla.records.items():
        if closed_loop.succeeded(rec) and ep in other.records:
            groups["kept" if closed_loop.succeeded(other.records[ep]) else "lost"].append(ep)
    return groups, dict(vanilla.records)


def records_estimator(records: list[dict]) -> str:
    """The estimator file the records' rows ran with (``--estimator`` where they name several or none)."""
    names = sorted({r["estimator"] for r in records if r.get("estimator")})
    if len(names) != 1:
        raise JNDPatchError(f"the records name {len(names)} estimator files ({', '.join(names) or 'none'}); "
                            "pass --estimator")
    return names[0]


def frames_dir_of(frames_dir: Path, ep: Episode) -> Path:
    return frames_dir / f"{ep[0]}_task{ep[1]}_trial{ep[2]}"


def replay_vanilla(policy, ep: Episode, record: dict, frames_dir: Path) -> list[ObservationSample] | None:
    """Vanilla's episode ``ep`` again, every query's observation kept (observation shards cached
    under ``frames_dir``, the actions' digest in their description); None when its actions differ
    from ``record``'s (not the recorded episode)."""
    from jnd_patch.libero import load_tasks, run_episode
    from jnd_patch.libero.episode import episode_seed

    out = frames_dir_of(frames_dir, ep)
    if not any(out.glob(SHARD_GLOB)):
        task = load_tasks(ep[0], [ep[1]])[0]
        seen: list = []
        try:
            result = run_episode(policy, task, ep[2], on_query=seen.append,
                                 seed=episode_seed(int(record["seed"]), ep[0], ep[1], ep[2]))
        finally:
            task.close()
        with ShardWriter(out, shard_size=len(seen), description={"actions_sha256": result.actions_sha256}) as w:
            for o in seen:
                w.add(np.stack(o.images), o.instruction, o.proprio, episode=ep[2], step=o.step)
    if describe_shards(out)["sources"] != [{"actions_sha256": record["actions_sha256"]}]:
        return None
    return [s for path in list_shards(out) for s in read_shard(path)]


def per_episode(values: list[float], lengths: list[int]) -> list[list[float]]:
    """A run's per-pair values cut back into episodes (``lengths``: scored pairs of each)."""
    out, i = [], 0
    for n in lengths:
        out.append(values[i:i + n])
        i += n
    if i != len(values):
        raise ValueError(f"{len(values)} pairs do not fill episodes of {sum(lengths)}")
    return out


def gripper_open(vanilla: list[list]) -> list[bool]:
    """Per scored pair: whether vanilla's chunk commands an open gripper (most of its steps)."""
    return [bool((ref[..., 6] > GRIPPER_OPEN).float().mean() > 0.5) for refs in vanilla for ref in refs[1:]]


def _mean(xs: list[float]) -> str:
    return f"{statistics.mean(xs):.4f}" if xs else "--"


def summary_table(by_group: dict[str, list[Result]], lengths: dict[str, list[int]],
                  phases: dict[str, list[bool]]) -> str:
    """Per row (setting and ranker) and group: mean chunk L1, the mean of each episode's worst query,
    and L1 by phase. Every group holds the same rows in the same order."""
    lines = ["| setting | ranker | group | episodes | pairs | chunk L1 | worst query per episode | "
             "L1, gripper open | L1, gripper closed |", "|---|---|---|---|---|---|---|---|---|"]
    for rows in zip(*by_group.values(), strict=True):
        for group, res in zip(by_group, rows, strict=True):
            l1 = res.metrics["L1"]
            worst = [max(e) for e in per_episode(l1, lengths[group]) if e]
            opened = [v for v, o in zip(l1, phases[group], strict=True) if o]
            closed = [v for v, o in zip(l1, phases[group], strict=True) if not o]
            lines.append(f"| {res.setting.label} | {res.ranker} | {group} | {len(lengths[group])} | {len(l1)} | "
                         f"{_mean(l1)} | {_mean(worst)} | {_mean(opened)} ({len(opened)}) | "
                         f"{_mean(closed)} ({len(closed)}) |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", required=True, help="the policy the records rolled out (checkpoints/bc-...)")
    p.add_argument("--estimator", help="default: the one the records' rows ran with")
    p.add_argument("--records", nargs="+", required=True, help="closed-loop grid directories (episodes*.jsonl)")
    p.add_argument("--lost", required=True, help="the row whose lost episodes to study, as the paired page names it "
                   "(e.g. budgeted_0.875_jnd, or 'budgeted_0.875_jnd [ROW_ID]' where several settings share a label)")
    p.add_argument("--settings", nargs="+", required=True, help="policy:ratio[:key=value] as bench_jnd.py")
    p.add_argument("--rankers", nargs="+", default=["jnd", "fastv", "random", "vla_cache", "vla_pruner"])
    p.add_argument("--frames", required=True, help="directory caching the replayed episodes' observations")
    p.add_argument("--max-episodes", type=int, default=None, help="per group, the first N (default: all)")
    add_markdown_argument(p)
    args = p.parse_args(argv)
    torch.set_num_threads(1)  # the simulator renders on the same core
    with recorded(args.markdown, f"Lost episodes, open loop on their own states: {Path(args.model).name}",
                  __file__, argv):
        _run(args)


def _run(args: argparse.Namespace) -> None:
    from jnd_patch.libero.run import default_loader
    from jnd_patch.training.train import load_target

    model = os.path.normpath(args.model)  # as the rollouts record it
    records = [r for r in closed_loop.load(args.records) if r["model"] == model]
    groups, vanilla_records = split_episodes(records, args.lost)
    estimator_path = args.estimator or records_estimator(records)
    if args.max_episodes is not None:
        groups = {g: eps[:args.max_episodes] for g, eps in groups.items()}
    print(f"{args.model}: vanilla won {sum(map(len, groups.values()))} of the episodes both rows ran; "
          f"{args.lost} lost {len(groups['lost'])} of them and kept {len(groups['kept'])}"
          + (f" (first {args.max_episodes} per group)" if args.max_episodes is not None else ""))
    policy = default_loader(args.model, device=torch.device("cpu"), dtype=None, suite=next(iter(vanilla_records))[0])
    t0 = time.perf_counter()
    episodes: dict[str, list[list[ObservationSample]]] = {}
    for group, eps in groups.items():
        episodes[group] = []
        for ep in eps:
            obs = replay_vanilla(policy, ep, vanilla_records[ep], Path(args.frames))
            if obs is None:
                print(f"skipped {ep}: the replay's actions differ from the record's "
                      f"(recorded on {vanilla_records[ep].get('cpu') or 'an unnamed CPU'})")
            else:
                episodes[group].append(obs)
    kept = sum(map(len, episodes.values()))
    print(f"replay: {time.perf_counter() - t0:.0f} s; {kept} of {sum(map(len, groups.values()))} episodes acted as "
          "their records, bit for bit (same actions digest), and are scored\n")

    target = load_target(args.model)
    estimator = jnd_patch.load_estimator(estimator_path).eval()
    print(f"estimator: {estimator_path}\n")
    by_group: dict[str, list[Result]] = {}
    lengths = {g: [len(e) - 1 for e in eps] for g, eps in episodes.items()}
    phases: dict[str, list[bool]] = {}
    for group, eps in episodes.items():
        if not eps:  # the row lost (or kept) none, or every one was skipped
            print(f"**{group}**: no episodes to score\n")
            continue
        vanilla = vanilla_responses(target, eps)
        phases[group] = gripper_open(vanilla)
        by_group[group] = [run(target, eps, vanilla, parse_setting(s), r, estimator if r == "jnd" else None,
                               RANDOM_SEEDS if r == "random" else (0,))
                           for s in args.settings for r in args.rankers]
    for group, results in by_group.items():
        print(f"**{group}** ({len(episodes[group])} episodes): deviation from vanilla on its own states "
              f"(mean ± sd over pairs)\n\n{fidelity_table(results, ['L1', 'grip'])}\n")
    print("chunk L1 by group: the worst query of each episode (mean over episodes) and the phase vanilla is in "
          "(pairs in brackets)\n")
    print(summary_table(by_group, {g: lengths[g] for g in by_group}, phases) + "\n")
    rows = []
    for group, results in by_group.items():
        for setting in args.settings:
            label = parse_setting(setting).label
            mine = next((r for r in results if r.ranker == "jnd" and r.setting.label == label), None)
            for other in results:
                if mine is not None and other.ranker != "jnd" and other.setting.label == label:
                    rows.append((f"{label}, {group}", paired(mine, other, "L1")))
    if rows:
        print("paired on the same pairs: jnd against each proxy (gain > 0 favours jnd; the episode is the unit: "
              "two-sided sign test over episodes, bootstrap 95 % interval resampling episodes)\n")
        print(paired_table(rows) + "\n")
    for group, eps in groups.items():
        print(f"{group}: " + ", ".join(f"task {t} trial {i}" for _, t, i in eps))


if __name__ == "__main__":
    main()
