#!/usr/bin/env bash
# One DAgger round by expert takeover on the suite OFT policy (docs/training.md#dagger-by-expert-takeover),
# end to end and resumable: every stage skips what is already on disk, so after a kill the same command
# goes on where it stopped. Both cores work in every stage (two processes, one thread each).
#
#   WORK=/path/with/30GB nohup bash scripts/dagger_round.sh > dagger.log 2>&1 &
#
# Its size: TRIALS training-demo states per task, two draws each, for the takeovers (default 10), STEPS
# fine-tune steps (1500), WARMUP of them warming up (200), LRS the fine-tunes' learning rates ("1e-4 3e-4"),
# EXTRA_WEIGHT the chance a fine-tune batch comes from the takeovers alone (0: uniform aggregation, every
# row equally likely), BENCH_TRIALS benchmark states per task in stage 6 (10). With one learning rate
# there is nothing to choose: stages 4 and 5 are skipped, that fine-tune goes to stage 6, and the old
# policy's benchmark episodes run on the core the fine-tune leaves free.
#
# Stages (defaults): (1) the suite's 500 demonstrations (skipped if DEMOS holds them), (2) 200 takeover
# episodes from the policy's training-demo states, (3) two fine-tunes side by side (lr 1e-4 and 3e-4),
# (4) the old policy and both fine-tunes vanilla on the initial states of the policy's held-out demos,
# (5) the winner by the rule fixed in advance (highest held-out-demo success, ties: the lower held-out
# chunk L1), (6) the winner and the old policy on the benchmark's initial states (100 episodes each, on
# this machine, so the comparison is paired on the same episodes and the same CPU).
# The benchmark's states are used only in stage 6, after the choice.
set -euo pipefail
cd "$(dirname "$0")/.."
: "${WORK:?set WORK (a directory with about 30 GB free)}"
MODEL=${MODEL:-checkpoints/bc-oft-object}
TRIALS=${TRIALS:-10} STEPS=${STEPS:-1500} WARMUP=${WARMUP:-200} BENCH_TRIALS=${BENCH_TRIALS:-10} EXTRA_WEIGHT=${EXTRA_WEIGHT:-0}
read -r -a LRS <<< "${LRS:-1e-4 3e-4}"
DEMOS=${DEMOS:-$WORK/suite-demos}
export MUJOCO_GL=${MUJOCO_GL:-egl} LP_NUM_THREADS=${LP_NUM_THREADS:-1} OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
mkdir -p "$WORK/logs"
stage() { echo "== $(date -u +%H:%M:%S) $*"; }
both() {  # CMD... with SHARD replaced by 0/2 and 1/2, side by side
  local i pids=()
  for i in 0 1; do "${@//SHARD/$i/2}" >> "$WORK/logs/$STEP-$i.log" 2>&1 & pids+=($!); done
  for i in "${pids[@]}"; do wait "$i"; done
}

STEP=demos; stage "1. demonstrations -> $DEMOS"
python -m jnd_patch.libero.demos --suite libero_object --demos-per-task 50 --workers 2 --out "$DEMOS" \
  --no-progress > "$WORK/logs/demos.log" 2>&1

STEP=takeover; stage "2. takeover episodes -> $WORK/takeover"
both python -m jnd_patch.training.takeover --model "$MODEL" --demos "$DEMOS" --trials "$TRIALS" --draws 2 \
  --max-takeover 160 --out "$WORK/takeover" --shard SHARD --no-progress

bench() {  # MODEL SHARD...: vanilla on the benchmark's initial states -> $WORK/bench
  python examples/libero_rollout.py --model "$1" --suite libero_object --trials "$BENCH_TRIALS" --policy none \
    --out "$WORK/bench" "${@:2}" --no-progress
}

STEP=finetune; stage "3. fine-tunes -> $WORK/runs"
pids=()
if (( ${#LRS[@]} == 1 )); then  # the free core: the old policy on the benchmark (stage 6 resumes it)
  bench "$MODEL" > "$WORK/logs/bench-old.log" 2>&1 & pids+=($!)
fi
for lr in "${LRS[@]}"; do
  python -m jnd_patch.training.policy_train --demos "$DEMOS" --extra-demos "$WORK/takeover" --init "$MODEL" \
    --out "$WORK/runs/dagger1-lr$lr" --steps "$STEPS" --warmup "$WARMUP" --lr "$lr" --extra-weight "$EXTRA_WEIGHT" \
    --eval-every 250 --save-every 250 --eval-frames 512 --resume --no-progress > "$WORK/logs/finetune-lr$lr.log" 2>&1 & pids+=($!)
done
for p in "${pids[@]}"; do wait "$p"; done

if (( ${#LRS[@]} == 1 )); then
  WINNER="$WORK/runs/dagger1-lr${LRS[0]}"; stage "4-5. one fine-tune, nothing to choose: $WINNER"
else
STEP=heldout; stage "4. vanilla on the held-out demos' initial states -> $WORK/heldout"
for m in "$MODEL" "${LRS[@]/#/$WORK/runs/dagger1-lr}"; do
  both python examples/libero_rollout.py --model "$m" --suite libero_object --init-states "heldout-demos:$DEMOS" \
    --trials 5 --policy none --out "$WORK/heldout" --shard SHARD --no-progress
done
python -m jnd_patch.libero.paired --out "$WORK/heldout" --markdown "$WORK/heldout-paired.md"

STEP=choose; stage "5. the winner"
WINNER=$(python - "$WORK" "${LRS[@]}" <<'EOF'
import json, sys
from pathlib import Path
from jnd_patch.libero.records import read_records
work = Path(sys.argv[1])
runs = [work / "runs" / f"dagger1-lr{lr}" for lr in sys.argv[2:]]
recs = [r for r in read_records(work / "heldout") if not r.get("interrupted")]
def score(run):
    mine = [r for r in recs if Path(r["model"]).resolve() == run.resolve()]
    l1 = json.loads((run / "config.json").read_text())["provenance"]["final"]["heldout"]["l1"]
    print(f"{run.name}: {sum(r['success'] for r in mine)}/{len(mine)} held-out-demo episodes, held-out L1 {l1:.4f}",
          file=sys.stderr)
    return (sum(bool(r["success"]) for r in mine) / max(len(mine), 1), -l1)
print(max(runs, key=score))
EOF
)
echo "winner: $WINNER"
fi

STEP=bench; stage "6. $WINNER and $MODEL on the benchmark's states -> $WORK/bench"
both bench "$WINNER" --shard SHARD
both bench "$MODEL" --shard SHARD
python -m jnd_patch.libero.paired --out "$WORK/bench" --markdown "$WORK/bench-paired.md"
stage "done: $WORK/bench-paired.md"
