#!/usr/bin/env bash
# Splatting kernel-v2 experiments on the GPU machine (issue 19), one call of <= 10 minutes on a bare machine.
# BENCHMARKS.md 1b found the two raster kernels at 62-81% of a fwd+bwd (the backward alone 47-63%), the sort at
# 1.5-5%. This call measures, side by side in one process per variant:
#   1. the backward kernel's variants (profile_splat stages): RasterConfig.bwd_groups 1 (one block-wide reduction
#      per gradient field and chunk) vs 8 (per-warp partial sums, summed in XLA), at chunk 4 and 8;
#   2. ncu's launch statistics, occupancy and warp-stall summary of one forward and one backward launch (v1 and
#      the grouped backward), at 65536 Gaussians x 8 scenes;
#   3. gsplat's fwd / fwd+bwd on the same rows (bench_splat), for the ratio.
# Everything goes to /tmp/splat_v2, re-packed into $OUT/splat_v2.tar.gz after each step (a cut-off call keeps what is
# done; two files come back: that tar and timeline.txt).
#
# Here, once: bash ../shared/gpu/wheels.sh   (fills .whl; carry [".whl"], timeout_s 600)
# Command:    ROWS=16384x1,65536x8 bash benchmarks/gpu_splat_v2.sh
# Knobs: ROWS, BUDGET (seconds for the whole command, 560), CHUNKS ("4 8": the chunk sizes profiled), NCU (1: the ncu
# step; 0 skips it, e.g. to share one call with other work).
set -u
ROWS=${ROWS:-16384x1,65536x8}
CHUNKS=${CHUNKS-4 8}  # CHUNKS= (empty) skips the profile step
NCU=${NCU:-1}
BUDGET=${BUDGET:-560}
OUT=${OUT:-/tmp/gpu_out}
T0=$(date +%s)
. benchmarks/gpu_env.sh
W=/tmp/splat_v2
mkdir -p "$W"
cap() { local t; t=$(tmo "$1"); [ "$t" -gt "$2" ] && t=$2; echo "$t"; }  # tmo $1, at most $2 s
pack() { tar -czf "$OUT/splat_v2.tar.gz" -C "$W" . 2>/dev/null; }
note "start: $(nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null || echo cpu), rows $ROWS"
for chunk in $CHUNKS; do
  for groups in 1 8; do
    tag=c${chunk}_g${groups}
    timeout "$(cap 200 90)" python3 -m benchmarks.profile_splat --rows "$ROWS" --no-tiled --chunk "$chunk" \
      --bwd-groups "$groups" --budget-s 60 --out "$W/profile_$tag.md" > "$W/profile_$tag.log" 2>&1
    note "profile $tag rc $? ($(grep -c '^|' "$W/profile_$tag.md" 2>/dev/null || echo 0) table lines)"; pack
  done
done
if [ "$NCU" = 1 ] && command -v ncu > /dev/null; then
  for groups in 1 8; do
    timeout "$(cap 110 100)" ncu --target-processes all --kernel-name regex:splat_raster --launch-count 4 \
      --section LaunchStats --section Occupancy --section WarpStateStats --section SpeedOfLight \
      python3 -m benchmarks.profile_splat --rows 65536x8 --no-tiled --bwd-groups "$groups" --reps 1 --min-reps 0 \
      --max-s 0.1 --budget-s 30 > "$W/ncu_g$groups.txt" 2>&1
    note "ncu bwd_groups $groups rc $?"; pack
  done
else
  note "ncu skipped (NCU=$NCU, or not installed)"
fi
timeout "$(tmo 10)" python3 -m benchmarks.bench_splat --sizes 16384,65536 --scenes 1,8 --budget-s 100 \
  > "$W/bench_splat.log" 2>&1
note "bench_splat rc $?"; pack
note "done"
