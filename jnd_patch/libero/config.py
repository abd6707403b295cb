"""What one rollout run is asked to do: its settings (table rows) and every flag of the script.

``RolloutConfig``'s fields declare ``examples/libero_rollout.py``'s command line
(``jnd_patch.cli``); ``check_config`` refuses bad flags before anything slow is loaded.
"""

from __future__ import annotations

import ast
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..cli import flag
from ..errors import JNDPatchError, check_int
from ..patch import PatchSettings
from ..rankers import RANKERS
from . import protocol
from .records import parse_shard
from .splits import parse_init_states

VANILLA = "none"


@dataclass(frozen=True)
class Setting:
    """One row of the tables: a compression policy, its ratio and ranker (vanilla: none, 0, -)."""

    policy: str
    ratio: float
    ranker: str

    @property
    def label(self) -> str:
        return "vanilla" if self.policy == VANILLA else f"{self.policy}_{self.ratio:g}_{self.ranker}"


def parse_options(items: list[str]) -> dict[str, object]:
    """``KEY=VALUE`` pairs; values are Python literals (numbers, tuples, True), ``inf`` / ``-inf`` (floats:
    ``--option margin=inf`` is jnd_threshold's "cap only"), or plain strings."""
    out: dict[str, object] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise JNDPatchError(f"--option {item!r}: expected KEY=VALUE, e.g. k_stable=150")
        if value.strip().lower() in ("inf", "+inf", "-inf", "infinity", "-infinity"):
            out[key] = float(value)
            continue
        try:
            out[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            out[key] = value
    return out


@dataclass
class RolloutConfig:
    """Everything ``examples/libero_rollout.py`` takes: each field declares its own flag
    (``jnd_patch.cli``), so the script's command line is built from this class."""

    model: str = field(default="tiny", metadata=flag(
        help="tiny | tiny-oft | hub id | local path; '{suite}' expands to e.g. libero-spatial"))
    suites: list[str] = field(default_factory=lambda: ["libero_spatial"], metadata=flag(
        "--suite", nargs="+", help=f"one or more of {sorted(protocol.SUITES)}"))
    task_ids: list[int] | None = field(default=None, metadata=flag(
        nargs="+", type=int, help="task indices (default: all)"))
    trials: int = field(default=protocol.TRIALS_PER_TASK, metadata=flag(help="trials per task (initial states)"))
    init_states: str = field(default="benchmark", metadata=flag(
        help="benchmark (the suite's fixed initial states) | train-demos:DIR | heldout-demos:DIR (those of the "
        "demonstrations in DIR that --model, a policy_train checkpoint, trained on / held out: validation "
        "rollouts that leave the benchmark's states unseen)"))
    policies: list[str] = field(default_factory=lambda: ["strict_guarded"], metadata=flag(
        "--policy", nargs="+", help="none (vanilla) | soft | strict_guarded | jnd_threshold (--ratio is its cap; "
        "--option margin=ALPHA) | budgeted; several to compare"))
    ratios: list[float] = field(default_factory=lambda: [0.6], metadata=flag(
        "--ratio", "--ratios", nargs="+", type=float, help="reuse / prune ratio(s); one row per ratio and ranker"))
    rankers: list[str] = field(default_factory=lambda: ["jnd"], metadata=flag(
        "--ranker", nargs="+", help="jnd (needs --estimator) | random | vla_cache | ... ; several to sweep"))
    estimator: str | None = field(default=None, metadata=flag(
        help="estimator .safetensors file or save_pretrained directory; '{suite}' expands as in --model"))
    seed: int = field(default=protocol.EVAL_SEED, metadata=flag(help="seed of every episode (with suite, task, trial)"))
    device: str = field(default="auto", metadata=flag(help="auto | cpu | cuda | cuda:N"))
    dtype: str = field(default="auto", metadata=flag(
        help="auto (real checkpoints: bfloat16 on GPU, float32 on CPU; the tiny models stay float32 on GPU too) | "
        "float32 | bfloat16"))
    max_steps: int | None = field(default=None, metadata=flag(type=int, help="cut episodes at this many policy steps"))
    out: Path = field(default=Path("out/libero"), metadata=flag(type=Path, help="directory for records and tables"))
    shard: tuple[int, int] = field(default=(0, 1), metadata=flag(
        default=None, convert=parse_shard, help="i/n: run the (task, trial) pairs whose task id + trial is i "
        "mod n (default under accelerate launch: its rank and world size)"))
    save_frames: Path | None = field(default=None, metadata=flag(
        type=Path, help="write per-step overlays, one GIF and one heatmap sheet per episode"))
    save_every: int = field(default=1, metadata=flag(
        help="with --save-frames: every k-th control step (a query is drawn when its action chunk covers a "
        "multiple of k)"))
    retry_errors: bool = field(default=False, metadata=flag(
        help="rerun episodes recorded with an error (interrupted ones always rerun)"))
    progress: bool = field(default=True, metadata=flag("--no-progress", action="store_false", help="no progress bar"))
    threads: int | None = field(default=None, metadata=flag(
        type=int, help="torch CPU threads (default on CPU: 1, the renderer shares the cores; untouched on GPU)"))
    options: dict[str, Any] = field(default_factory=dict, metadata=flag(
        "--option", action="append", default=[], metavar="KEY=VALUE", convert=lambda items: parse_options(items),
        help="more jnd_patch.apply options, e.g. --option k_stable=150 --option compress_views=(0,)"))

    def __post_init__(self) -> None:
        # one spelling per path: the records' keys and the tables name the model and estimator by it, so
        # "./checkpoints/x/" and "checkpoints/x" must not be two models whose rows never pair
        self.model = os.path.normpath(self.model)
        if self.estimator is not None:
            self.estimator = os.path.normpath(self.estimator)

    def settings(self) -> list[Setting]:
        out = [Setting(VANILLA, 0.0, "-")] if VANILLA in self.policies else []
        out += [Setting(p, float(r), k) for p in self.policies if p != VANILLA for r in self.ratios
                for k in self.rankers]
        return list(dict.fromkeys(out))  # a flag value given twice is one setting, run once


def check_config(cfg: RolloutConfig) -> None:
    """Refuse bad flags before anything slow is loaded: suites, policies, ratios, rankers, patch
    options, the estimator files, counts."""
    for suite in cfg.suites:
        protocol.suite_spec(suite)
    parse_init_states(cfg.init_states)
    if not cfg.policies:
        raise JNDPatchError("--policy: name at least one of none, soft, strict_guarded, jnd_threshold, budgeted")
    compress = [s for s in cfg.settings() if s.policy != VANILLA]
    unknown = sorted(set(cfg.options) - set(PatchSettings.option_names()))
    if unknown:
        raise JNDPatchError(f"--option: unknown option(s) {unknown}; see jnd_patch.PatchSettings")
    for s in compress:
        if s.ranker not in RANKERS:
            raise JNDPatchError(f"--ranker: unknown ranker {s.ranker!r}; use one of {sorted(RANKERS)}")
        try:
            PatchSettings(policy=s.policy, ratio=s.ratio, ranker=s.ranker, **cfg.options)
        except (TypeError, ValueError) as exc:  # a wrongly typed --option value
            raise JNDPatchError(f"setting {s.label} with --option {cfg.options}: {exc}") from exc
        except JNDPatchError as exc:
            raise JNDPatchError(f"--policy / --ratio / --option: {exc}") from exc
    if compress and "jnd" in cfg.rankers and not cfg.estimator:
        raise JNDPatchError(
            "ranker 'jnd' (the default) needs an Action-JND estimator: pass --estimator PATH (a .safetensors "
            "file written by jnd_patch.save_estimator, trained for this checkpoint), or choose another ranker, "
            "e.g. --ranker vla_cache or --ranker random"
        )
    if cfg.estimator and (compress or cfg.save_frames is not None):
        for suite in cfg.suites:
            path = Path(expand(cfg.estimator, suite)).expanduser()
            if not path.is_file():
                what = "is a directory, not a file" if path.is_dir() else "does not exist"
                raise JNDPatchError(f"--estimator {cfg.estimator}: {path} {what} (suite {suite})")
    if Path(cfg.out).exists() and not Path(cfg.out).is_dir():
        raise JNDPatchError(f"--out {cfg.out} is a file; records and tables go into a directory")
    counts = {"--trials": cfg.trials, "--save-every": cfg.save_every, "--max-steps": cfg.max_steps,
              "--threads": cfg.threads}
    for name, value in counts.items():
        if value is not None:
            check_int(name, value, 1, error=JNDPatchError,
                      hint=" (an episode of 0 steps would record a failure that never ran)" if name == "--max-steps"
                      else "")


def expand(template: str | None, suite: str) -> str | None:
    """``{suite}`` -> the hub spelling of the suite (``libero_spatial`` -> ``libero-spatial``)."""
    return None if template is None else template.replace("{suite}", suite.replace("_", "-"))


__all__ = ["VANILLA", "RolloutConfig", "Setting", "check_config", "expand", "parse_options"]
