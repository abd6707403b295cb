"""What the scripted expert did per task, read back from the demonstration files it wrote.

``python -m jnd_patch.libero.demo_report DIR [--markdown docs/results/expert.md]``: per task, the
demonstrations recorded, the fresh initial states they took (``attempt`` of each demo: 0 = the
first placement drawn for that index succeeded), the first-attempt success rate, how many
demos needed a regrasp, and the episode lengths. Indices that failed every attempt are not in
the files; ``collection.jsonl`` (one summary line per collection run) counts them.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import JNDPatchError
from ..pages import publish


@dataclass
class TaskReport:
    """One task's demonstrations, as the expert recorded them."""

    task: str
    demos: int
    first_attempt: int  # demos whose first fresh placement succeeded
    attempts: int  # placements tried for the recorded demos (failed indices excluded)
    regrasped: int  # demos in which the expert regrasped at least once
    steps: list[int]

    @property
    def first_attempt_rate(self) -> float:
        return self.first_attempt / self.demos if self.demos else float("nan")


def task_report(path: Path) -> TaskReport:
    """The report of one ``<task>_demo.hdf5`` (opened read-only; torn demos are not counted)."""
    import h5py

    with h5py.File(path, "r") as f:
        if "data" not in f:
            raise JNDPatchError(f"{path.name} has no 'data' group: not a LIBERO demonstration file")
        info = json.loads(f["data"].attrs.get("problem_info", "{}"))
        groups = [f["data"][n] for n in f["data"] if n.startswith("demo_") and f["data"][n].attrs.get("complete")]
        attempts = [int(g.attrs.get("attempt", 0)) for g in groups]
        return TaskReport(task=info.get("language_instruction", path.stem.removesuffix("_demo").replace("_", " ")),
                          demos=len(groups), first_attempt=sum(a == 0 for a in attempts),
                          attempts=sum(a + 1 for a in attempts),
                          regrasped=sum(int(g.attrs.get("regrasps", 0)) > 0 for g in groups),
                          steps=[int(g["actions"].shape[0]) for g in groups])


def collection_failures(out_dir: Path) -> tuple[int, int]:
    """(demonstration indices that failed every attempt, runs summarised) from ``collection.jsonl``."""
    path = out_dir / "collection.jsonl"
    if not path.exists():
        return 0, 0
    runs = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return sum(int(r.get("failed", 0)) for r in runs), len(runs)


def markdown(reports: list[TaskReport], failures: tuple[int, int]) -> str:
    lines = ["| task | demos | first-attempt success | placements tried | regrasped | steps mean (min-max) |",
             "|---|---|---|---|---|---|"]
    for r in reports:
        s = np.asarray(r.steps or [0])
        lines.append(f"| {r.task} | {r.demos} | {r.first_attempt}/{r.demos} ({100 * r.first_attempt_rate:.0f} %) | "
                     f"{r.attempts} | {r.regrasped} | {s.mean():.0f} ({s.min()}-{s.max()}) |")
    total = sum(r.demos for r in reports)
    first = sum(r.first_attempt for r in reports)
    failed, runs = failures
    lines += ["", f"{total} demonstrations over {len(reports)} tasks; {first} succeeded on their first fresh "
              f"placement ({100 * first / total:.1f} %)." if total else "No demonstrations.",
              f"Demonstration indices that failed all attempts (from {runs} finished collection run(s) in "
              f"collection.jsonl): {failed}. A run stopped before its end writes no summary line."]
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m jnd_patch.libero.demo_report", description=__doc__.split("\n")[0])
    p.add_argument("demos", help="directory of <task>_demo.hdf5 files written by python -m jnd_patch.libero.demos")
    p.add_argument("--markdown", default=None, help="also write the table as a results page (docs/results/...)")
    args = p.parse_args(argv)
    out_dir = Path(args.demos)
    files = sorted(out_dir.glob("*_demo.hdf5"))
    if not files:
        raise SystemExit(f"no *_demo.hdf5 files in {out_dir}: record them with python -m jnd_patch.libero.demos")
    text = markdown([task_report(f) for f in files], collection_failures(out_dir))
    publish(text, args.markdown, "Scripted expert on the demonstration tasks")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())


__all__ = ["TaskReport", "collection_failures", "main", "markdown", "task_report"]
