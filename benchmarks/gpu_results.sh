#!/usr/bin/env bash
# One self-contained results call on the GPU machine (each call there starts on a bare machine, at most 10 minutes).
#
#   STAGE=policy   PRESET=default bash benchmarks/gpu_results.sh   # #7: the GEM3D row (teacher carried in runs/),
#                                                                  #     then #3's collection benchmarks
#   STAGE=all      PRESET=default bash benchmarks/gpu_results.sh   # #5 and #7 in one call: GEM3D and ManiGaussian
#                                                                  #     pretraining + eval, PerAct and GEM3D rows of
#                                                                  #     the view-shift table (TABLES=0: #5 only)
#
# Knobs (environment): TASKS (view-shift tasks), STEPS / EPISODES (policy steps, evaluation episodes per task and
# shift), PRETRAIN_ARGS (overrides for both pretraining runs), BUDGET (seconds the whole command may take).
# Checked end to end on CPU: PRESET=tiny TASKS=meat_on_grill STEPS=20 EPISODES=2 for every stage (the
# 1,024-scene benchmark excepted).
#
# Independent jobs share the one GPU (no JAX process preallocates its memory), so the wall times
# recorded in the rows are under contention; throughput benchmarks (#3) run alone at the end. Everything a
# later call needs is copied under $OUT: the teacher's config and exported parameters, results/*.csv, logs.
# Budget: every job has a timeout so that the whole command returns before the 600 s limit.
set -u
PRESET=${PRESET:-default}
STAGE=${STAGE:-all}
BUDGET=${BUDGET:-570}
OUT=${OUT:-/tmp/out}
TASKS=${TASKS:-phone_on_base,meat_on_grill,turn_tap}
STEPS=${STEPS:-}
EPISODES=${EPISODES:-}
TABLES=${TABLES:-1}  # STAGE=all: 0 = pretraining only (#5)
PRETRAIN_ARGS=${PRETRAIN_ARGS:-}  # overrides for both pretraining runs, e.g. "--collect.episodes 30"
LOG=$OUT/logs
mkdir -p "$LOG" "$OUT/results" "$OUT/runs"
T0=$(date +%s)
left() { echo $((BUDGET - ($(date +%s) - T0))); }
export XLA_PYTHON_CLIENT_PREALLOCATE=false
extra=()
[ -n "$STEPS" ] && extra+=(--steps "$STEPS")
[ -n "$EPISODES" ] && extra+=(--episodes "$EPISODES")
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > "$LOG/device.txt" 2>&1 || true
git rev-parse --short HEAD > "$LOG/commit.txt" 2>/dev/null || true

save_pretrain() {  # copy what the policy call needs (config + exported params) and the evaluation
  for w in runs/pretrain_${PRESET} runs/pretrain_${PRESET}_manigaussian; do
    [ -d "$w" ] || continue
    mkdir -p "$OUT/$w/export"
    cp -f "$w"/config.json "$w"/eval.json "$w"/metrics.jsonl "$w"/novel_views.png "$OUT/$w/" 2>/dev/null
    cp -f "$w"/export/* "$OUT/$w/export/" 2>/dev/null
    # killed before its export: keep the latest orbax checkpoint (restore_model falls back to it)
    [ -f "$w/export/params.npz" ] || cp -r "$w"/ckpt "$OUT/$w/" 2>/dev/null
  done
}
save_results() {
  cp -f results/viewshift_${PRESET}.* "$OUT/results/" 2>/dev/null
  for d in runs/policy_${PRESET}_viewshift*; do  # the policies' training curves
    [ -d "$d" ] && mkdir -p "$OUT/$d" && cp -f "$d"/metrics.jsonl "$d"/config.json "$OUT/$d/" 2>/dev/null
  done
  true
}

if [ "$STAGE" = policy ]; then
  # the GEM3D row, with the teacher trained by the pretrain call (carried into runs/pretrain_$PRESET)
  timeout $(( $(left) - 200 )) python -m experiments.table --preset "$PRESET" --name "viewshift_${PRESET}" \
      --tasks "$TASKS" --methods gem3d "${extra[@]}" > "$LOG/table_gem3d.txt" 2>&1
  echo "gem3d table rc=$? at $(( $(date +%s) - T0 )) s" >> "$LOG/timeline.txt"
  save_results
  # #3 throughput, alone on the GPU: all four pretraining scenes, 1,024 scenes, expert rollouts
  timeout $(( $(left) - 5 )) python -m benchmarks.bench_env --tasks close_jar,meat_off_grill,turn_tap,phone_on_base \
      --scenes 1024 --expert 1024 --repeats 2 --out "$OUT/env_1024.md" > "$LOG/bench_env.txt" 2>&1
  echo "bench_env rc=$? at $(( $(date +%s) - T0 )) s" >> "$LOG/timeline.txt"
elif [ "$STAGE" = all ]; then
  # Everything in one call (when device time allows only one): the pretraining data (one process per task),
  # GEM3D and ManiGaussian pretraining side by side (#5), the PerAct row from the start and the GEM3D row as soon as
  # its teacher exists (#7). Front-view demonstrations are collected once, by the PerAct run; the GEM3D run waits
  # for them.
  TABLE=
  if [ "$TABLES" = 1 ]; then
    timeout $(( $(left) - 15 )) python -m experiments.table --preset "$PRESET" --name "viewshift_${PRESET}" \
        --tasks "$TASKS" --methods peract "${extra[@]}" > "$LOG/table_peract.txt" 2>&1 &
    TABLE=$!
  fi
  read -r ROOT PTASKS H W < <(python -c "
from experiments import configs; from gem3d_jax import config as c; import sys
r = c.apply_overrides(configs.pretrain_preset('$PRESET'), sys.argv[1:])
print(r.data.root, ','.join(r.data.tasks), r.collect.height, r.collect.width)" $PRETRAIN_ARGS)
  NEP=$(python -c "
from experiments import configs; from gem3d_jax import config as c; import sys
print(c.apply_overrides(configs.pretrain_preset('$PRESET'), sys.argv[1:]).collect.episodes)" $PRETRAIN_ARGS)
  pids=()
  for t in ${PTASKS//,/ }; do
    python -m experiments.collect --task "$t" --episodes "$NEP" --views surround8 --height "$H" --width "$W" \
        --batch-size "$NEP" --out "$ROOT" > "$LOG/collect_pretrain_$t.txt" 2>&1 &
    pids+=($!)
  done
  for p in "${pids[@]}"; do wait "$p"; done
  echo "collected pretraining data at $(( $(date +%s) - T0 )) s" >> "$LOG/timeline.txt"
  timeout $(( $(left) - 10 )) python -m experiments.pretrain --preset "$PRESET" --method manigaussian $PRETRAIN_ARGS \
      > "$LOG/pretrain_manigaussian.txt" 2>&1 &
  M=$!
  timeout $(( $(left) - 10 )) python -m experiments.pretrain --preset "$PRESET" $PRETRAIN_ARGS > "$LOG/pretrain_gem3d.txt" 2>&1
  echo "gem3d pretrain rc=$? at $(( $(date +%s) - T0 )) s" >> "$LOG/timeline.txt"
  save_pretrain
  G=
  if [ "$TABLES" = 1 ]; then
    NT=$(echo "$TASKS" | tr ',' '\n' | grep -c .)
    while [ "$(grep -c 'expert success' "$LOG/table_peract.txt")" -lt "$NT" ] && kill -0 $TABLE 2>/dev/null; do sleep 2; done
    timeout $(( $(left) - 8 )) python -m experiments.table --preset "$PRESET" --name "viewshift_${PRESET}_gem3d" \
        --tasks "$TASKS" --methods gem3d "${extra[@]}" > "$LOG/table_gem3d.txt" 2>&1 &
    G=$!
  fi
  wait $M; echo "manigaussian pretrain rc=$? at $(( $(date +%s) - T0 )) s" >> "$LOG/timeline.txt"
  save_pretrain
  if [ -n "$TABLE" ]; then wait $TABLE; echo "peract table rc=$? at $(( $(date +%s) - T0 )) s" >> "$LOG/timeline.txt"; fi
  if [ -n "$G" ]; then wait $G; echo "gem3d table rc=$? at $(( $(date +%s) - T0 )) s" >> "$LOG/timeline.txt"; fi
  cp -f results/viewshift_${PRESET}_gem3d.* "$OUT/results/" 2>/dev/null
  save_results
else
  echo "unknown STAGE=$STAGE (all | policy)"; exit 2
fi
echo "done at $(( $(date +%s) - T0 )) s" >> "$LOG/timeline.txt"
cat "$LOG/timeline.txt"
tail -n 3 "$LOG"/*.txt
