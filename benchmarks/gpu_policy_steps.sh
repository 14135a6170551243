#!/usr/bin/env bash
# One GPU call (issue 12): does closed-loop success of the `small` PerAct policy (no teacher) grow with training
# steps? Per task: collect its 20 demonstrations, train STEPS steps (the cosine schedule spans all of them), save at
# the fractions FRACS, and evaluate every saved checkpoint on EPISODES train-view episodes (env seed 1000, layouts
# disjoint from the demonstrations'). Each step runs under a timeout inside BUDGET; whatever finished comes back in
# $OUT/steps.tar.gz (eval JSONs, logs, each run's config.json and metrics.jsonl; no checkpoints) and timeline.txt.
#   command: STEPS=15000 TASKS=meat_on_grill,open_jar,phone_on_base bash benchmarks/gpu_policy_steps.sh
#   carry:   [".whl"]                                                   timeout_s: 600
# Knobs: TASKS, STEPS (15000), FRACS (0.2,0.6,1.0), EPISODES (25), BUDGET (seconds for the whole command, 560),
# POLICY_ARGS (extra overrides of every policy run, e.g. "--policy.lr 3e-3"), ORACLE (e.g. "trans": the final checkpoint
# is evaluated once more with those action parts from the oracle, experiments.evaluate --oracle-parts),
# RUNS (instead of TASKS: runs separated by ';', each "LABEL TASK [overrides]", e.g.
#   RUNS="film_meat meat_on_grill --policy.lang_film true;film128_meat meat_on_grill --policy.lang_film true
#   --collect.height 128 --collect.width 128 --data.root runs/data_small128/front"; POLICY_ARGS applies to every run).
set -u
TASKS=${TASKS:-meat_on_grill,open_jar,phone_on_base}
STEPS=${STEPS:-15000}
FRACS=${FRACS:-0.2,0.6,1.0}
EPISODES=${EPISODES:-25}
BUDGET=${BUDGET:-560}
POLICY_ARGS=${POLICY_ARGS:-}
ORACLE=${ORACLE:-}
OUT=${OUT:-/tmp/gpu_out}
T0=$(date +%s)
. benchmarks/gpu_env.sh  # time helpers, timeline, environment (the wheels carried in .whl)
W=/tmp/policy_steps
mkdir -p "$W"
pack() { tar -czf "$OUT/steps.tar.gz" -C "$W" --exclude=ckpt . 2>/dev/null; }
note "start: $(nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null || echo cpu), tasks $TASKS, $STEPS steps"
SAVED=$(python3 -c "import sys; print(' '.join(str(round(float(f) * int(sys.argv[1]))) for f in sys.argv[2].split(',')))" \
        "$STEPS" "$FRACS")
RUNS=${RUNS:-}
if [ -z "$RUNS" ]; then for t in ${TASKS//,/ }; do RUNS="$RUNS${RUNS:+;}$t $t"; done; fi
IFS=';' read -r -a RUN_LIST <<< "$RUNS"
for r in "${RUN_LIST[@]}"; do
  read -r lbl t extra <<< "$r"
  [ "$(left)" -lt 120 ] && { note "no time left for $lbl"; break; }
  wd=$W/$lbl
  # shellcheck disable=SC2086
  timeout "$(tmo 60)" python3 -m experiments.policy --preset small --task "$t" --workdir "$wd" --no-eval \
      --policy.distill none --train.steps "$STEPS" --policy.total_steps "$STEPS" --train.save_fractions "$FRACS" \
      $POLICY_ARGS $extra > "$W/train_$lbl.log" 2>&1
  note "$lbl ($t $extra): training rc $? ($(tail -n 1 "$W/train_$lbl.log" | cut -c1-160))"; pack
  for s in $SAVED; do
    [ "$(left)" -lt 30 ] && { note "no time left for $lbl step $s"; break; }
    timeout "$(tmo 20)" python3 -m experiments.evaluate --checkpoint "$wd" --step "$s" --task "$t" \
        --episodes "$EPISODES" --batch-size "$EPISODES" --max-keyframes 10 --out "$W/eval_${lbl}_$s.json" \
        > "$W/eval_${lbl}_$s.log" 2>&1
    note "$lbl step $s: eval rc $? ($(grep -i 'success' "$W/eval_${lbl}_$s.log" | tail -n 1 | cut -c1-160))"; pack
  done
  if [ -n "$ORACLE" ] && [ "$(left)" -ge 30 ]; then
    o=eval_${lbl}_${STEPS}_oracle_${ORACLE//,/_}
    timeout "$(tmo 10)" python3 -m experiments.evaluate --checkpoint "$wd" --step "$STEPS" --task "$t" \
        --episodes "$EPISODES" --batch-size "$EPISODES" --max-keyframes 10 --oracle-parts "$ORACLE" --out "$W/$o.json" \
        > "$W/$o.log" 2>&1
    note "$lbl step $STEPS, oracle $ORACLE: eval rc $? ($(grep -i 'success' "$W/$o.log" | tail -n 1 | cut -c1-160))"; pack
  fi
done
note "done"
