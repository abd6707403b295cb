#!/usr/bin/env bash
# The closed-loop grid of docs/rollouts.md on one policy: every row on the same (task, state) pairs of
# a suite, as one shard of two. Resumable: a rerun adds only what is missing; a larger KEY_TRIALS /
# OTHER_TRIALS extends every row to more states.
#
#   MODEL=checkpoints/NAME MARGIN=0.5 OUT=out/grid bash scripts/closed_loop_grid.sh 0/2 &
#   MODEL=checkpoints/NAME MARGIN=0.5 OUT=out/grid bash scripts/closed_loop_grid.sh 1/2 &
#   wait; python -m jnd_patch.libero.paired --out out/grid --markdown docs/results/closed-loop.md
#
# MODEL: a shipped or trained checkpoint; ESTIMATOR defaults to MODEL/jnd-estimator.safetensors.
# MARGIN: jnd_threshold's margin, chosen on held-out demonstrations (bench_pareto), never on the
# benchmark's states. FAMILY=openvla adds the paper's Table I rows (strict_guarded 0.8).
# EXTRA: more flags for every row (e.g. "--task-ids 0 --max-steps 8" for a smoke run).
set -euo pipefail
SHARD=${1:?usage: closed_loop_grid.sh SHARD (0/2 or 1/2)}
: "${MODEL:?set MODEL}" "${MARGIN:?set MARGIN (chosen on held-out demonstrations)}" "${OUT:?set OUT}"
ESTIMATOR=${ESTIMATOR:-$MODEL/jnd-estimator.safetensors}
SUITE=${SUITE:-libero_object}
KEY_TRIALS=${KEY_TRIALS:-10}      # the rows the goals name: >= 100 episodes each over 10 tasks
OTHER_TRIALS=${OTHER_TRIALS:-5}   # the others start on a subset of the same states
FAMILY=${FAMILY:-oft}
CAP=0.6; [ "$FAMILY" = openvla ] && CAP=0.8
# one thread per shard for torch and for the renderer (llvmpipe): without LP_NUM_THREADS=1 two shards
# oversubscribe the cores and an episode takes several times longer
export MUJOCO_GL=${MUJOCO_GL:-egl} LP_NUM_THREADS=${LP_NUM_THREADS:-1} OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}

run() {  # TRIALS then the row's flags
  local trials=$1; shift
  python examples/libero_rollout.py --model "$MODEL" --estimator "$ESTIMATOR" --suite "$SUITE" \
    --trials "$trials" --shard "$SHARD" --out "$OUT" --no-progress ${EXTRA:-} "$@"
}

# key rows first, so that a stopped grid holds them on the most states
run "$KEY_TRIALS" --policy none
# "jnd beats every proxy" needs every proxy at 0.875 on the same episodes
run "$KEY_TRIALS" --policy budgeted --ratio 0.875 --ranker jnd fastv random
run "$KEY_TRIALS" --policy budgeted --ratio 0.875 --ranker vla_pruner vla_cache
run "$KEY_TRIALS" --policy jnd_threshold --ratio "$CAP" --option margin="$MARGIN"
# the diagnosis of jnd's loss at 0.875: the same budget split evenly between the views (jnd keeps
# under 1 % of its tokens in the agentview otherwise), with random as its control
run "$KEY_TRIALS" --policy budgeted --ratio 0.875 --ranker jnd random --option per_view_budget=True
run "$OTHER_TRIALS" --policy budgeted --ratio 0.875 --ranker vla_cache vla_pruner fastv --option per_view_budget=True
[ "$FAMILY" = openvla ] && run "$KEY_TRIALS" --policy strict_guarded --ratio 0.8 --ranker jnd vla_cache
# the other rows
run "$OTHER_TRIALS" --policy budgeted --ratio 0.75 --ranker jnd vla_pruner vla_cache fastv random
run "$OTHER_TRIALS" --policy strict_guarded --ratio 0.6 --ranker jnd vla_cache
run "$OTHER_TRIALS" --policy soft --ratio 0.6 --ranker jnd vla_cache
