"""Roll out OpenVLA / OpenVLA-OFT (or their tiny random stand-ins) on LIBERO, patched or not,
and report the paper's metrics (Tables I-III): success per suite and mean, FLOPs, relative
FLOPs, query latency, control frequency, achieved reuse / prune ratio.

    # main job: tiny random model on CPU, a short real rollout, vanilla vs KV reuse at 0.6
    python examples/libero_rollout.py --model tiny --task-ids 0 --trials 1 --max-steps 30 \\
        --policy none strict_guarded --ratio 0.6 --ranker vla_cache random

    # a paper table row block on GPUs: 4 suites x 500 episodes, one shard per GPU, then merge
    accelerate launch --num_processes 8 examples/libero_rollout.py \\
        --model openvla/openvla-7b-finetuned-{suite} --estimator est/openvla-{suite}.safetensors \\
        --suite libero_spatial libero_object libero_goal libero_10 --policy none strict_guarded \\
        --ratio 0.3 0.6 0.8 --ranker jnd vla_cache random --out out/table1
    python examples/libero_rollout.py --merge --out out/table1

Per-episode records are appended to OUT/episodes*.jsonl as episodes finish; rerunning the same
command resumes. Each record carries a fingerprint of what else changes the numbers (estimator
path and file hash, a local checkpoint's weights hash, --option values, dtype, device type,
--max-steps, --seed): a rerun with other values runs its own episodes and gets its own table
rows (tagged with the fingerprint id and listed under the table) instead of resuming old ones.
A crashed episode is recorded as failed with its error and the run goes on; Ctrl-C records
the current episode as interrupted (left out of the numbers, counted in the table, rerun on
resume), a second Ctrl-C within 3 s stops. Every episode is seeded from (--seed, suite, task,
trial), so shards and resumed runs draw what one unsharded run draws.

--markdown PATH also writes the tables as a results page (``jnd_patch.pages.write_page``: the
command, commit and machine on top), e.g. docs/results/libero-oft-object0.md.

--save-frames DIR writes, per episode, DIR/NAME/step_XXXX.png (XXXX: the control step of the
query), the animation DIR/NAME.gif and the sheet DIR/NAME_sheet.png; vanilla episodes get the
plain frames (with the JND heatmap when --estimator is given).
"""

from __future__ import annotations

import argparse
import sys

from jnd_patch.cli import add_arguments, from_args
from jnd_patch.errors import JNDPatchError
from jnd_patch.libero.config import RolloutConfig
from jnd_patch.libero.run import merge_results, run_rollouts
from jnd_patch.libero.tables import markdown
from jnd_patch.pages import command_line, write_page


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The flags of :class:`RolloutConfig` (declared on its fields) plus ``--merge`` and ``--markdown``."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(ap, RolloutConfig)
    ap.add_argument("--merge", action="store_true", help="only merge OUT's shard records into results.json/.md")
    ap.add_argument("--markdown", metavar="PATH", default=None,
                    help="also write the tables as a results page (e.g. docs/results/libero-oft-object0.md); "
                         "a sharded run writes it at --merge")
    return ap.parse_args(argv)


def config(args: argparse.Namespace) -> RolloutConfig:
    return from_args(RolloutConfig, args)


def write_markdown(path: str, text: str, argv: list[str] | None) -> None:
    """The tables (``results.md``'s text) as a results page: command, commit and machine on top."""
    command = command_line([__file__, *(sys.argv[1:] if argv is None else argv)])
    page = write_page(path, "LIBERO closed loop (paper Tables I-III)", text, command=command)
    print(f"results page -> {page}")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        if args.merge:
            _, text = merge_results(args.out)
            print(f"{text}\nresults -> {args.out / 'results.md'}, {args.out / 'results.json'}")
            if args.markdown:
                write_markdown(args.markdown, text, argv)
        else:
            cfg = config(args)
            recorder = None
            if cfg.save_frames is not None:
                from jnd_patch.viz import EpisodeRecorder

                recorder = EpisodeRecorder(cfg.save_frames, every=cfg.save_every)
            rows = run_rollouts(cfg, recorder=recorder)
            if args.markdown and cfg.shard[1] == 1:
                write_markdown(args.markdown, markdown(rows), argv)  # the text results.md was written with
            elif args.markdown:
                print(f"--markdown: shard {cfg.shard[0]}/{cfg.shard[1]}; write the page with --merge --markdown")
    except JNDPatchError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
