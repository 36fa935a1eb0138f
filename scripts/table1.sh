#!/usr/bin/env bash
# The paper's Table 1 on our simulator, task by task: for each task, `dexdeform pipeline` trains the
# models on the task's scripted demonstrations, explores (Algorithm 2) and evaluates TrajOpt, BC,
# NN-TrajOpt, Skill-Only and DexDeform on 5 held-out goals; then `dexdeform table` writes
# docs/results/table1.md / .json / table1_<task>.png with the paper's numbers beside ours, and the
# task's trained models (after exploration) are copied to models/<task>/.
#
# Resumable: every step of the pipeline resumes (demonstrations and goals kept, training from its
# checkpoint, exploration from its round and goal, evaluation from its finished goals), so after a kill
# rerun the same command. Run a subset with `bash scripts/table1.sh folding rope`.
#
# The scale (every reduced setting is written beside the numbers, in table1.md and each summary.json):
# evaluation and exploration scenes at the tasks' full particle counts and horizons; the refinement's
# gradients at REFINE_PARTICLES per object; small model preset. Override with the variables below.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-out}
TASKS=("$@")
[ ${#TASKS[@]} -gt 0 ] || TASKS=(folding rope bun dumpling wrap flip)
DEMOS=${DEMOS:-10}
TRAIN_ITERS=${TRAIN_ITERS:-1500}
SKILL_ITERS=${SKILL_ITERS:-10000}
ROUNDS=${ROUNDS:-2}
GOALS_PER_ROUND=${GOALS_PER_ROUND:-}  # empty: one goal per demonstration per round (the paper's practice)
REFINE_ITERATIONS=${REFINE_ITERATIONS:-10}
REFINE_PARTICLES=${REFINE_PARTICLES:-1000}
REFINE_LR=${REFINE_LR:-}  # empty: eval's default (1e-4 from planned or demonstrated actions)
PARTICLES=${PARTICLES:-0}
METHODS=${METHODS:-trajopt,bc,nn-trajopt,skill-only,dexdeform}
# The planner of Skill-Only, DexDeform and the exploration (`pipeline --planner`): whole-horizon,
# one plan per episode, each of the J candidates (recorded skill sequences of the library, one
# N(0, I) draw) simulated to the end and the nearest to the goal executed, as the released planner
# chooses among its candidates by simulating them; PLAN_ITERATIONS Adam iterations on the latent
# objective first (default 0: the objective only ranks the library, since Adam on it moves the skills
# where the decoder no longer reproduces recorded motion; docs/results.md). PLANNER=receding
# re-plans every 2 skills as before.
PLANNER=${PLANNER:-whole-horizon}
PLAN_ITERATIONS=${PLAN_ITERATIONS:-}
planner=(--planner "$PLANNER")
[ -n "$PLAN_ITERATIONS" ] && planner+=(--plan-iterations "$PLAN_ITERATIONS")

cargo build --release -p dexdeform
bin=target/release/dexdeform
for task in "${TASKS[@]}"; do
  echo "==== $task ($(date -u +%H:%M) UTC)"
  "$bin" pipeline --output "$OUT" --folder "table1/$task" --task "$task" --demos "$DEMOS" --goals 5 \
    --particles "$PARTICLES" --train-iterations "$TRAIN_ITERS" --skill-iterations "$SKILL_ITERS" --rounds "$ROUNDS" \
    --refine-iterations "$REFINE_ITERATIONS" --refine-particles "$REFINE_PARTICLES" --methods "$METHODS" "${planner[@]}" \
    ${REFINE_LR:+--refine-lr "$REFINE_LR"} \
    ${GOALS_PER_ROUND:+--goals-per-round "$GOALS_PER_ROUND"}
  # The task's models, for the browser and for planning without training.
  mkdir -p "models/$task"
  src="$OUT/table1/$task/explore/model"
  [ -d "$src" ] || src="$OUT/table1/$task/run"
  for f in "$src"/*.safetensors "$src"/config.json "$src"/*-history.json; do
    # Not the latents cache (a training by-product, rebuilt from the data when missing).
    case "$(basename "$f")" in latents-*) continue ;; esac
    [ -e "$f" ] && cp -f "$f" "models/$task/"
  done
  du -sh "models/$task"
  # The evaluations' JSON (per goal, settings, wall time, commit) beside the table.
  mkdir -p "docs/results/table1/$task"
  cp -f "$OUT/table1/$task"/eval/eval_*.json "docs/results/table1/$task/"
  cp -f "$OUT/table1/$task"/summary.json "docs/results/table1/$task/summary.json"
  [ -f "$OUT/table1/$task/explore/rounds.json" ] && cp -f "$OUT/table1/$task"/explore/rounds.{json,png} "docs/results/table1/$task/"
  "$bin" table --results docs/results/table1 -o docs/results
done
echo "Table 1: docs/results/table1.md (and table1.json, table1_<task>.png); models in models/<task>/"
