#!/usr/bin/env bash
# The view-shift tables on the GPU machine (issue 16), as a sequence of calls of at most 10 minutes each on a bare
# machine. Every call runs this same script with the same knobs: it carries in what the last call brought back
# (gpu_state/state.tar), does whatever units of the table fit its budget (experiments/table.py: teachers, policies,
# evaluations; finished units are skipped), and writes what the next call needs under $OUT.
#
# Once, here, in the project root:
#   bash ../shared/gpu/wheels.sh                       # .whl/: mujoco, mujoco-mjx 3.17.0, trimesh, gsplat (~40 MiB)
#   echo /gpu_state/ >> .git/info/exclude && mkdir -p gpu_state
# Each call (the device tool's `run`), the same every time until the table is complete:
#   command:  COMMIT=<short hash> PRESET=default SEEDS=0 bash benchmarks/gpu_results.sh
#   carry:    [".whl", "gpu_state"]                     timeout_s: 600
#   then, here:  cp <files_at>/state.tar gpu_state/state.tar        # what the next call carries in
#                cp <files_at>/viewshift_default.{csv,md,json,png} results/    # the table so far
#   <files_at>/timeline.txt ends with "TABLE COMPLETE", or "TABLE INCOMPLETE: N unit(s) left" (then call again).
#
# Sizes (limits: 64 MiB travel in, counting the working tree; at most 8 files of <= 16 MiB, 64 MiB in all, back):
#   in:   working tree ~2.5 MiB + .whl 39.3 MiB (41.2 MB) + gpu_state/state.tar <= 15.5 MiB         -> <= 58 MiB
#   back: state.tar <= 15.5 MiB, <name>.csv/.md/.json/.png (< 1 MiB), logs.tar.gz, timeline.txt    -> 7 files
#   state.tar holds, in this order while it stays under 15.5 MiB: the units and the table's results; the teachers'
#   config and exported parameters (default preset: GEM3D 6.1 MiB, ManiGaussian-style 2.1 MiB); the policies'
#   configs and training curves; then checkpoints of policies whose evaluations are unfinished (tiny ~4 MiB a policy
#   fit; a default-preset policy checkpoint, ~80 MiB with its optimiser state, never does: such a policy is
#   retrained by the next call, and the table's budget starts a policy only when it and its evaluations fit); a
#   teacher's latest checkpoint while its export is missing (default GEM3D ~18 MiB: does not fit).
#   Demonstrations and pretraining data are re-collected (deterministic, collection seed 0), not carried.
#
# Per call: wheels (~15 s); the teachers the methods need, if their exports are missing (pretraining data of the
# four scenes collected in parallel, the GEM3D and ManiGaussian-style teachers trained side by side, each under a
# timeout); then `python -m experiments.table` with the time left as --budget-s (the table records every unit's wall
# time and plans the next call's units at the median cost seen). Policy training and evaluation compile once per call and process; the seeds of a
# method reuse the compiled programs through JAX's persistent cache ($JAX_COMPILATION_CACHE_DIR, not carried).
#
# Knobs: PRESET (default), PROTOCOL (single_task), TASKS (the paper's six), METHODS (gem3d,peract; 'all'), SEEDS (0),
# EPISODES / VAL_EPISODES / MAX_KEYFRAMES / STEPS (the table's defaults), POLICY_SET ("policy.lr=1e-2 ...": --set), NAME, BUDGET (seconds for the whole command, 560),
# PRETRAIN_ARGS (overrides for both pretraining runs), TEACHER_S (at most this many seconds of pretraining in this call:
# the rest of the call goes to the table's units that need no teacher; the teacher resumes next call), TEACHER_BG
# (1: the missing teachers train in the background, beside the table's units that need none; one GPU shared; at
# PRESET=default the nine scenes' collection and the teacher's compile beside a policy did not fit one call: train
# that teacher alone), GUESS_S (cost assumed for a unit never timed, 240), GUESS_EVAL_S (the same for an evaluation, 40), COMMIT,
# PARALLEL (1; N: N tables side by side on the one GPU over disjoint groups of the tasks, or of the methods with
# PARALLEL_BY=methods (the multi-task protocol's only split), sharing one units folder, each with
# 0.9/N of its memory, planning every unit at COST_SCALE times its timed cost (default PARALLEL). First GPU call
# (H200, 2026-12-24, TASKS=turn_tap METHODS=gem3d,peract PARALLEL=2 PARALLEL_BY=methods BUDGET=480): the PerAct table
# retrained its policy and evaluated it in 296 s; the GEM3D table priced its policy at 1.5 x 281 = 421 s against 432 s
# left and started nothing, so no side-by-side timing yet: give such a call BUDGET=560, or COST_SCALE=1.2;
# on CPU, PRESET=tiny TASKS=meat_on_grill,phone_on_base METHODS=peract STEPS=20 EPISODES=4 VAL_EPISODES=4
# MAX_KEYFRAMES=2 PARALLEL=2: both tables complete in 72 and 87 s, and the one report and state.tar hold both tasks;
# TASKS=meat_on_grill METHODS=peract,gnfactor PARALLEL_BY=methods: 56 and 79 s, one report of both methods).
# Measured on an H100 (2026-12-24, small preset, GEM3D policies of 9,000 steps): three tables side by side
# (PARALLEL=3 COST_SCALE=1.2) ran 11 steps/s each, 33 in all, where one table alone ran ~45 steps/s (two policies
# and their evaluations in 477 s): policy training is GPU-bound, so side by side it is slower in all, and all three
# policies were cut at step ~4,250 by the call's end. Hence COST_SCALE defaults to PARALLEL (each unit priced at N
# times its cost alone); PARALLEL > 1 pays only where units are CPU-bound (collection, tiny presets on CPU).
# Checked end to end on CPU (2 cores), three calls each on a fresh copy of the tree with the last call's state.tar:
# PRESET=tiny TASKS=meat_on_grill METHODS=peract,gem3d STEPS=20 EPISODES=4 VAL_EPISODES=4 MAX_KEYFRAMES=2, then
# 1) SEEDS=0 BUDGET=580 PRETRAIN_ARGS="--train.steps 10": teacher, 2 policies, 10 evaluations, complete in 330 s;
# 2) SEEDS=0,1 BUDGET=200: peract seed 1 done, stopped before gem3d seed 1 (estimated 137 s, 69 s left);
# 3) SEEDS=0,1 BUDGET=300: gem3d seed 1, complete; state.tar 0.7 MiB each time.
# On an H100 (2026-12-22): PRESET=small, the six tasks, METHODS=gem3d,peract, SEEDS=0 in five calls (227, 276, 270,
# 481 and 187 s; the first with TEACHER_BG=1 trained the small teacher in 129 s beside the first policy), state.tar
# 0.8-1.9 MiB; results/viewshift_small.* and benchmarks/BENCHMARKS.md section 7. That run's last state.tar is
# committed as results/gpu_state/viewshift_small.tar (units, the small teacher's export, the policies' curves): to
# extend that table on a later day (e.g. SEEDS=0,1,2), start from it: cp results/gpu_state/viewshift_small.tar gpu_state/state.tar
# 2026-12-23: four more calls from it (SEEDS=0,1,2; 373, 541, 513, 97 s) did seed 1 and 2 of seed 2's six tasks;
# then three more calls (later that day, 529, 457, 213 s) finished seed 2: the committed tar is the complete table's
# state (4.2 MiB; SEEDS=0,1,2 reruns report TABLE COMPLETE at once).
# 2026-12-24 the small preset took the options that act (the local translation head, lr 3e-3, clipping 10, label
# sigmas 0.5, distill_voxels 1, 9,000 steps: results/policy_learning.md). Its table is viewshift_small_v2, started
# from two units (meat_on_grill, GEM3D and PerAct); to continue it:
#   cp results/gpu_state/viewshift_small_v2.tar gpu_state/state.tar
#   COMMIT=<hash> PRESET=small NAME=viewshift_small_v2 TASKS=meat_on_grill,phone_on_base,turn_tap METHODS=gem3d,peract SEEDS=0
# Later that day turn_tap's expert changed (version 2: the turn is always counter-clockwise; envs/tasks/tap.py). The
# same command now retires the table's two turn_tap policies of the old expert (units to units/stale/, runs to
# policies/stale/) and trains them again: two more calls, one per policy.
# Seed 1, later still (H100, commit 0a6b6ca), one call per task, each training its task's two policies (~200 s
# each alone on the GPU) and evaluating them: TASKS=meat_on_grill (477 s), then TASKS=phone_on_base (476 s), with
# METHODS=gem3d,peract SEEDS=0,1 BUDGET=530. Left: TASKS=turn_tap SEEDS=0,1 (one call), then SEEDS=0,1,2 per task
# (three calls). The report's "Not run" names the policies the whole grid lacks even when a call's own grid is done.
# 2026-12-25 (commit 428e195), SEEDS=0,1,2: TASKS=meat_on_grill BUDGET=560 (H200, 499 s: GEM3D's seed 2, 357 s of
# training; PerAct's did not fit the 34 s left), TASKS=meat_on_grill,phone_on_base (H100, 333 s: PerAct meat_on_grill
# seed 2, 240 s; GEM3D phone_on_base, priced at 391 s, did not fit), TASKS=phone_on_base METHODS=gem3d BUDGET=460
# (H100, 409 s: 316 s of training). A policy and its evaluations take ~300 s (PerAct) to ~410 s (GEM3D) of a call, so
# one call holds one GEM3D policy, or two PerAct ones. Then (commit d815f9d, all H200): TASKS=phone_on_base,turn_tap
# METHODS=peract BUDGET=560 (338 s: phone_on_base's PerAct, 327 s; turn_tap's priced at 276 s, did not fit),
# TASKS=turn_tap METHODS=gem3d,peract BUDGET=560 (411 s: GEM3D's), BUDGET=320 (19 s: 276 s priced, 269 s left,
# nothing ran: give a lone PerAct policy BUDGET >= 340), BUDGET=350 (263 s: PerAct's; TABLE COMPLETE for the three
# tasks x three seeds). A call's back files count: with bench logs beside them keep the total at 8 files.
# The `default` preset's policy took the small preset's options on 2026-12-25 (experiments/configs.py). Its first
# call (H100, commit 175b730, PRESET=default TASKS=meat_on_grill METHODS=peract,gem3d SEEDS=0 TEACHER_BG=1 BUDGET=560
# STATE=gpu_state/default.tar: its own state file, so the small table's stays as it is) finished nothing: the nine
# scenes' pretraining data (50 surround-8 episodes each, nine processes) took 232 s beside the policy's own
# demonstrations (162 s, 118 s of it compiling); the teacher then ran 281 s without logging its first step (load,
# compile; the timeout killed it, and its log was silent: teachers now log with GEM3D_PROGRESS=1); the PerAct policy
# trained 2,500 of its 9,000 steps at 96 ms a step (bench_joint, alone on the GPU: 98.3 ms at batch 8, where the
# token-grid head of d815f9d took 18.9 ms at batch 4), so a default policy does not fit a call: its three dilated
# context convolutions on the 48^3 x 64 volume are 71% of the step's 2.5 TFLOP (XLA's cost analysis), run at ~25
# TFLOP/s. Since then 'auto' runs dilated convolutions on interleaved sub-grids on the GPU (nn/layers.py,
# PolicyConfig.conv_impl). Next, one call each:
#   python3 -m benchmarks.bench_conv3d --out $OUT/bench_conv3d.md; for i in lax auto; do python3 -m
#     benchmarks.bench_joint --preset default --methods peract --set policy.conv_impl=$i; done   (~2 min: which path)
#   (first: cp results/gpu_state/viewshift_default.tar gpu_state/default.tar, the first call's units and curves)
#   STATE=gpu_state/default.tar PRESET=default TASKS=meat_on_grill METHODS=gem3d BUDGET=560   (the teacher alone)
#   STATE=gpu_state/default.tar PRESET=default TASKS=meat_on_grill METHODS=peract,gem3d       (a policy per call)
# The older small tables were made under the preset's earlier options; to extend one, give them back (a policy
# directory of other settings is refused):
#   viewshift_small        STEPS=3000 POLICY_SET="policy.lr=1e-3 policy.grad_clip_norm=0 policy.trans_label_sigma=1.0
#                          policy.rot_label_sigma=1.0 policy.trans_tokens=true policy.lang_film=false
#                          policy.film_proprio=false policy.trans_context=0 policy.distill_voxels=0"
#   viewshift_small_local  STEPS=9000 POLICY_SET="policy.lr=1e-3 policy.grad_clip_norm=0 policy.trans_label_sigma=1.0
#                          policy.rot_label_sigma=1.0 policy.distill_voxels=0"
#   viewshift_small_dv     the same without policy.distill_voxels=0.
set -u
PRESET=${PRESET:-default}
PROTOCOL=${PROTOCOL:-single_task}
TASKS=${TASKS:-}
METHODS=${METHODS:-gem3d,peract}
SEEDS=${SEEDS:-0}
EPISODES=${EPISODES:-}
VAL_EPISODES=${VAL_EPISODES:-}
MAX_KEYFRAMES=${MAX_KEYFRAMES:-}
STEPS=${STEPS:-}
POLICY_SET=${POLICY_SET:-}  # space-separated FIELD=VALUE overrides of every policy run (experiments.table --set)
BUDGET=${BUDGET:-560}
GUESS_S=${GUESS_S:-240}
GUESS_EVAL_S=${GUESS_EVAL_S:-40}  # a never-timed evaluation (small preset, H200: 26-32 s cold, 6 s warm)
PRETRAIN_ARGS=${PRETRAIN_ARGS:-}
STATE=${STATE:-gpu_state/state.tar}
PARALLEL=${PARALLEL:-1}  # tables side by side on the device, over disjoint task or method groups (1: one table)
PARALLEL_BY=${PARALLEL_BY:-}  # tasks | methods (default: tasks under single_task, methods under multi_task)
COST_SCALE=${COST_SCALE:-$PARALLEL}  # their planning cost factor (side by side on one GPU: N times the cost alone)
OUT=${OUT:-/tmp/gpu_out}
if [ -z "${NAME:-}" ]; then
  if [ "$PROTOCOL" = single_task ]; then NAME=viewshift_$PRESET; else NAME=viewshift_multi_$PRESET; fi
fi
T0=$(date +%s)
LOG=$OUT/logs
mkdir -p "$LOG" results
# ---- time helpers, timeline and environment (the wheels carried in .whl)
. benchmarks/gpu_env.sh
export GEM3D_COMMIT=${COMMIT:-$(git rev-parse --short HEAD 2>/dev/null || echo unknown)}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > "$LOG/device.txt" 2>&1 || echo cpu > "$LOG/device.txt"
note "start: preset $PRESET, protocol $PROTOCOL, $(cat "$LOG/device.txt"), commit $GEM3D_COMMIT"

# ---- carry in
if [ -f "$STATE" ]; then
  tar -xf "$STATE" && note "unpacked $STATE ($(du -h "$STATE" | cut -f1))"
else
  note "no $STATE: a first call"
fi

# ---- the teachers the methods need, when their exports are missing (side by side, each under a timeout)
NEED=$(python3 - "$METHODS" <<'EOF'
import sys
from experiments.table import METHODS
ms = list(METHODS) if sys.argv[1] == "all" else sys.argv[1].split(",")
print(" ".join(sorted({METHODS[m][1] for m in ms if METHODS[m][1]})))
EOF
)
MISSING=()
for k in $NEED; do
  w=runs/pretrain_$PRESET; [ "$k" = manigaussian ] && w=${w}_manigaussian
  [ -f "$w/export/params.npz" ] || MISSING+=("$k")
done
train_teachers() {  # pretraining data of the preset's scenes (collected in parallel), then the missing teachers
  read -r ROOT PTASKS NEP H W < <(python3 -c "
from experiments import configs; from gem3d_jax import config as c; import sys
r = c.apply_overrides(configs.pretrain_preset('$PRESET'), sys.argv[1:])
print(r.data.root, ','.join(r.data.tasks), r.collect.episodes, r.collect.height, r.collect.width)" $PRETRAIN_ARGS)
  pids=()
  for t in ${PTASKS//,/ }; do
    timeout "$(tmo 60)" python3 -m experiments.collect --task "$t" --episodes "$NEP" --views surround8 \
        --height "$H" --width "$W" --batch-size "$NEP" --out "$ROOT" > "$LOG/collect_pretrain_$t.txt" 2>&1 &
    pids+=($!)
  done
  for p in "${pids[@]}"; do wait "$p"; done
  note "pretraining data of $PTASKS collected"
  pids=()
  for k in "${MISSING[@]}"; do
    m=(); [ "$k" = manigaussian ] && m=(--method manigaussian)
    tt=$(tmo 45); [ -n "${TEACHER_S:-}" ] && [ "$TEACHER_S" -lt "$tt" ] && tt=$TEACHER_S
    GEM3D_PROGRESS=1 timeout "$tt" python3 -m experiments.pretrain --preset "$PRESET" "${m[@]}" --no-eval $PRETRAIN_ARGS \
        > "$LOG/pretrain_$k.txt" 2>&1 &
    pids+=($!)
  done
  i=0
  for p in "${pids[@]}"; do wait "$p"; note "teacher ${MISSING[$i]}: rc $?"; i=$((i + 1)); done
}
TPID=
if [ ${#MISSING[@]} -gt 0 ]; then
  if [ -n "${TEACHER_BG:-}" ]; then
    train_teachers & TPID=$!
    note "teachers ${MISSING[*]}: training in the background, beside the table"
  else
    train_teachers
  fi
fi

# ---- with TEACHER_S or TEACHER_BG: this call's table leaves out the methods whose teacher is unfinished
if [ -n "${TEACHER_S:-}${TEACHER_BG:-}" ]; then
  METHODS=$(python3 - "$METHODS" "$PRESET" <<'EOF'
import os, sys
from experiments.table import METHODS
ms = list(METHODS) if sys.argv[1] == "all" else sys.argv[1].split(",")
def ready(m):
    k = METHODS[m][1]
    w = f"runs/pretrain_{sys.argv[2]}" + ("_manigaussian" if k == "manigaussian" else "")
    return k is None or os.path.exists(os.path.join(w, "export", "params.npz"))
print(",".join(m for m in ms if ready(m)))
EOF
)
  note "methods with a finished teacher (or none needed): ${METHODS:-none}"
fi

# ---- the table: whatever units fit the time left
args=(--protocol "$PROTOCOL" --preset "$PRESET" --name "$NAME" --methods "$METHODS" --seeds "$SEEDS" --guess-s "$GUESS_S"
      --guess-eval-s "$GUESS_EVAL_S")
[ -n "$TASKS" ] && args+=(--tasks "$TASKS")
[ -n "$EPISODES" ] && args+=(--episodes "$EPISODES")
[ -n "$VAL_EPISODES" ] && args+=(--val-episodes "$VAL_EPISODES")
[ -n "$MAX_KEYFRAMES" ] && args+=(--max-keyframes "$MAX_KEYFRAMES")
[ -n "$STEPS" ] && args+=(--steps "$STEPS")
for kv in $POLICY_SET; do args+=(--set "$kv"); done
if [ -n "$METHODS" ] && [ "$(left)" -gt 60 ] && [ "$PARALLEL" -gt 1 ]; then
  # PARALLEL tables side by side on the one device over disjoint groups (round robin) of the tasks or of the methods
  # (PARALLEL_BY; a multi-task policy spans every task, so that protocol splits methods), one units folder; each
  # plans at COST_SCALE times the units' timed costs, since they share the GPU (and its memory)
  mapfile -t GROUPS_ < <(python3 - "$TASKS" "$PROTOCOL" "$PARALLEL" "$METHODS" "$PARALLEL_BY" <<'EOF2'
import sys
from experiments.table import ABLATION_TASKS, METHODS, PAPER_TASKS
tasks, protocol, p, methods, by = sys.argv[1:6]
tasks = [t for t in tasks.split(",") if t] or list(PAPER_TASKS if protocol == "single_task" else ABLATION_TASKS)
methods = list(METHODS) if methods == "all" else methods.split(",")
by = by or ("tasks" if protocol == "single_task" else "methods")
if by not in ("tasks", "methods") or (by == "tasks" and protocol != "single_task"):
    sys.exit(f"PARALLEL_BY={by}: tasks (single_task only) or methods")
items = tasks if by == "tasks" else methods
p = min(int(p), len(items))
print("--" + by)
print("\n".join(",".join(items[i::p]) for i in range(p)))
EOF2
)
  FLAG=${GROUPS_[0]:-}; GROUPS_=("${GROUPS_[@]:1}")
  case "$FLAG" in --tasks|--methods) ;; *) note "PARALLEL: no valid split (see above); one table"; FLAG= ;; esac
fi
if [ -n "${FLAG:-}" ]; then
  base=()  # the table's arguments without the split flag
  skip=0
  for a in "${args[@]}"; do
    if [ "$skip" = 1 ]; then skip=0; continue; fi
    if [ "$a" = "$FLAG" ]; then skip=1; continue; fi
    base+=("$a")
  done
  frac=$(python3 -c "print(f'{0.9 / ${#GROUPS_[@]}:.2f}')")
  pids=(); i=0
  b=$(( $(left) - 40 ))
  for g in "${GROUPS_[@]}"; do
    XLA_PYTHON_CLIENT_MEM_FRACTION=$frac timeout "$(tmo 25)" python3 -m experiments.table "${base[@]}" "$FLAG" "$g" \
        --budget-s "$b" --cost-scale "$COST_SCALE" > "$LOG/table_$i.txt" 2>&1 &
    pids+=($!); i=$((i + 1))
  done
  i=0
  for p in "${pids[@]}"; do
    wait "$p"; note "table $i (${GROUPS_[$i]}) rc $? ($(grep -E '^TABLE' "$LOG/table_$i.txt" | tail -1))"; i=$((i + 1))
  done
  cat "$LOG"/table_*.txt > "$LOG/table.txt"
elif [ -n "$METHODS" ] && [ "$(left)" -gt 60 ]; then
  timeout "$(tmo 25)" python3 -m experiments.table "${args[@]}" --budget-s $(( $(left) - 40 )) \
      > "$LOG/table.txt" 2>&1
  note "table rc $? ($(grep -E '^TABLE' "$LOG/table.txt" | tail -1))"
else
  note "no time left for the table"
fi
# a table killed by its timeout leaves its outputs one unit behind: rewrite them from the units
python3 -m experiments.table "${args[@]}" --report-only > "$LOG/table_report.txt" 2>&1
grep -E '^TABLE|not run yet' "$LOG/table.txt" "$LOG/table_report.txt" 2>/dev/null | tail -1 >> "$TL"

if [ -n "$TPID" ]; then wait "$TPID"; note "background teachers done"; fi

# ---- carry out: one tar of <= 15.5 MiB, in priority order (experiments/table_state.py says what goes in)
python3 -m experiments.table_state pack --name "$NAME" --preset "$PRESET" --out "$OUT/state.tar" 2>&1 | tee -a "$TL"
cp -f results/"$NAME".* "$OUT/" 2>/dev/null
note "done"
tar -czf "$OUT/logs.tar.gz" -C "$OUT" logs && rm -rf "$LOG"

