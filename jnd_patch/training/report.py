"""How a behaviour-cloning run went, read back from its checkpoints' provenance (no model is run).

``python -m jnd_patch.training.report OUT [OUT ...] [--markdown docs/results/bc-training.md]``:
for each run, its data, architecture and schedule, then one row per held-out evaluation (step,
wall seconds, held-out metrics, the training batch's), the evaluation ``OUT.best`` holds marked.
A run still training is read from ``OUT.last``, so the page can be written while it goes on.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

from ..errors import JNDPatchError
from ..families.policies import POLICY_TAG
from ..pages import publish
from .policy_train import SELECTION, best_checkpoint, last_checkpoint

METRICS = {"oft": ("l1", "first_action_l1", "gripper_acc"), "openvla": ("loss", "ce", "token_acc",
                                                                         "within5_acc", "gripper_acc")}


def provenance(out: str | Path) -> tuple[dict, str]:
    """The run at ``out``: its provenance and family (final if it finished, else ``OUT.last``), and which was read."""
    out = Path(out)
    for path, state in ((out, "finished"), (last_checkpoint(out), "in progress")):
        config = path / "config.json"
        if config.exists():
            saved = json.loads(config.read_text())
            prov = saved.get("provenance")
            if not isinstance(prov, dict) or "history" not in prov or POLICY_TAG not in saved:
                raise JNDPatchError(f"{config} has no training provenance: not written by "
                                    "python -m jnd_patch.training.policy_train")
            return {**prov, "family": saved[POLICY_TAG]}, state
    raise JNDPatchError(f"no checkpoint at {out} or {last_checkpoint(out)}: train one with "
                        "python -m jnd_patch.training.policy_train --out " + str(out))


def best_step(out: str | Path) -> int | None:
    """The step ``OUT.best`` holds, or None if the run has no such checkpoint."""
    config = best_checkpoint(out) / "config.json"
    return int(json.loads(config.read_text())["provenance"]["step"]) if config.exists() else None


def _cell(metrics: dict, key: str) -> str:
    if key not in metrics:  # older runs: no separate loss when it was the plain cross-entropy
        return _cell(metrics, "ce") if key == "loss" and "ce" in metrics else "n/a"
    return f"{metrics[key]:.4f}"


def run_markdown(out: str | Path) -> str:
    """One run: what it trained on and how, then its evaluations."""
    prov, state = provenance(out)
    cfg, family, history = prov["config"], prov["family"], prov["history"]
    keys = METRICS[family]
    best = best_step(out)
    data = prov["data"]
    arch = (f"{cfg['layers']} layers x hidden {cfg['hidden']} ({cfg['heads']} heads / {cfg['kv_heads']} kv), "
            f"MLP {cfg['intermediate']}, conv stem {cfg['channels']} channels -> {cfg['vision_dim']}")
    lines = [f"## {Path(out).name} ({family}, {state}: step {prov['step']} of {cfg['steps']})", "",
             f"- Data: {data['demos']} demonstrations ({len(data['train_episodes'])} train, "
             f"{len(data['heldout_episodes'])} held out), {data['frames']} frames, "
             f"{len(data['instructions'])} instruction(s)",
             f"- Model: {arch}",
             f"- Schedule: batch {cfg['batch_size']}, lr {cfg['lr']} (warmup {cfg['warmup']}, cosine), "
             f"weight decay {cfg['weight_decay']}, label sigma {cfg.get('label_sigma', 0.0)} bins, seed {cfg['seed']}; "
             f"held-out metrics on {cfg['eval_frames']} frames",
             f"- Command: `{prov.get('command', '')}`",
             f"- `{Path(out).name}.best`: step {best} (lowest held-out {SELECTION[family]})" if best else
             f"- `{Path(out).name}.best`: " + ("none yet" if state == "in progress" else
                                                 "none (trained before the trainer kept one)"), ""]
    head = ["step", "seconds", *[f"held-out {k}" for k in keys], *[f"train batch {k}" for k in keys[:1]], "best"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for h in history:
        cells = [str(h["step"]), f"{h.get('seconds', float('nan')):.0f}", *[_cell(h["heldout"], k) for k in keys],
                 _cell(h["train_sample"], keys[0]), "yes" if h["step"] == best else ""]
        lines.append("| " + " | ".join(cells) + " |")
    pairs = [(b["step"] - a["step"], b["seconds"] - a["seconds"]) for a, b in zip(history, history[1:], strict=False)
             if b.get("seconds", 0.0) > a.get("seconds", 0.0)]  # seconds restart from 0 at each resume
    if pairs:
        steps, secs = sum(n for n, _ in pairs), sum(t for _, t in pairs)
        lines += ["", f"Wall time per step (evaluations included): {secs / steps:.2f} s over {steps} steps, "
                      "one torch thread"]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m jnd_patch.training.report", description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", help="OUT directories of python -m jnd_patch.training.policy_train")
    p.add_argument("--markdown", default=None, help="also write the tables as a results page (docs/results/...)")
    args = p.parse_args(argv)
    try:
        text = "\n\n".join(run_markdown(r) for r in args.runs)
    except JNDPatchError as e:
        raise SystemExit(str(e)) from None
    publish(text, args.markdown, "Behaviour cloning: how the policies trained")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())


__all__ = ["METRICS", "best_step", "main", "provenance", "run_markdown"]
