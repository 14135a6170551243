#!/usr/bin/env bash
# One short GPU call: does the `small` PerAct policy (no teacher) act? Trains it on meat_on_grill, then evaluates
# it in closed loop on the train view and under a moderate and a large shift, each step under a timeout so that the
# call returns inside the device's limit; whatever finished comes back under $OUT (logs, eval JSON, the run's last
# checkpoint as run.tar, so a next call resumes training instead of starting over).
#   command: BUDGET=400 STEPS=3000 bash benchmarks/gpu_small_policy.sh      carry: [".whl", "gpu_state"]
#   then, here: cp <files_at>/run.tar gpu_state/small_policy.tar
# (The full protocol, validation-chosen checkpoints and GEM3D included, is benchmarks/gpu_results.sh with
# PRESET=small; this is its cheapest first question.)
set -u
BUDGET=${BUDGET:-400}
STEPS=${STEPS:-3000}
TASK=${TASK:-meat_on_grill}
EPISODES=${EPISODES:-25}
OUT=${OUT:-/tmp/gpu_out}
T0=$(date +%s)
. benchmarks/gpu_env.sh  # time helpers, timeline, environment (the wheels carried in .whl)
W=runs/small_peract_$TASK
[ -f gpu_state/small_policy.tar ] && tar -xf gpu_state/small_policy.tar && note "resumed from gpu_state/small_policy.tar"
note "start: $(nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null || echo cpu), task $TASK, $STEPS steps"
timeout $(( $(left) * 55 / 100 )) python3 -m experiments.policy --preset small --task "$TASK" --workdir "$W" --no-eval \
    --policy.distill none --train.steps "$STEPS" --policy.total_steps "$STEPS" > "$OUT/train.txt" 2>&1
note "training rc $? ($(tail -n 1 "$OUT/train.txt" | cut -c1-200))"
for shift in none moderate large; do
  t=$(( $(left) - 40 )); [ "$t" -lt 20 ] && { note "no time left for shift $shift"; break; }
  [ "$shift" != large ] && t=$(( t / 2 ))
  timeout "$t" python3 -m experiments.evaluate --checkpoint "$W" --task "$TASK" --shift "$shift" \
      --episodes "$EPISODES" --batch-size "$EPISODES" --max-keyframes 10 --out "$OUT/eval_$shift.json" \
      --strip "$OUT/strip_$shift.png" > "$OUT/eval_$shift.txt" 2>&1
  note "eval $shift rc $? ($(grep -i success "$OUT/eval_$shift.txt" | tail -n 1 | cut -c1-200))"
done
python3 - "$W" "$OUT/run.tar" <<'EOF' | tee -a "$TL"
import glob, os, sys, tarfile
w, out = sys.argv[1:3]
steps = sorted(glob.glob(os.path.join(w, "ckpt", "[0-9]*")), key=lambda s: int(os.path.basename(s)))
keep = [p for p in [os.path.join(w, f) for f in ("config.json", "metrics.jsonl", "tokenizer.json")] if os.path.exists(p)]
keep += steps[-1:]
with tarfile.open(out, "w") as t:
    for p in keep:
        t.add(p)
print(f"run.tar: {os.path.getsize(out) / 2**20:.1f} MiB ({', '.join(os.path.basename(p) for p in keep)})")
EOF
cp -f "$W/metrics.jsonl" "$OUT/" 2>/dev/null
note "done"
