#!/usr/bin/env bash
# `make benchmark`: `make demo`'s pipeline (tools/demo.sh) for training seeds 0 and 1 on the same
# synthetic world, then the tables of both runs as mean ± half the range (max - min) / 2.
# Outputs: work_dirs/benchmark/seed{0,1}/ (each a full demo output) and work_dirs/benchmark/*.txt.
# Environment: PYTHON, DATA_DIR, BENCH_DIR, SEEDS (default "0 1").
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
PY="${PYTHON:-.venv/bin/python}"
OUT="${BENCH_DIR:-work_dirs/benchmark}"
SEEDS="${SEEDS:-0 1}"
start=$(date +%s)
for seed in $SEEDS; do
  printf '\n[make benchmark] seed %s (%ds)\n' "$seed" "$(( $(date +%s) - start ))"
  SEED=$seed DEMO_DIR="$OUT/seed$seed" PYTHON="$PY" bash tools/demo.sh
done
runs() {  # runs NAME FILE: NAME=seedA/FILE,seedB/FILE
  local paths=()
  for seed in $SEEDS; do paths+=("$OUT/seed$seed/$2"); done
  (IFS=,; echo "$1=${paths[*]}")
}
printf '\n[make benchmark] seeds %s, mean ± (max - min) / 2, done in %ds\n' "$SEEDS" "$(( $(date +%s) - start ))"
echo "LaGS and Per-Frame, the same stage-2 weights:"
"$PY" tools/analysis/compare_metrics.py "$(runs LaGS metrics_lags.json)" "$(runs Per-Frame metrics_perframe.json)" \
  | tee "$OUT/results.txt"
echo
echo "Table I analogue (baselines on the stage-1 model, LaGS after stage 2):"
"$PY" tools/analysis/compare_metrics.py \
  "$(runs Per-Frame metrics_s1_perframe.json)" "$(runs MinVIS metrics_s1_minvis.json)" \
  "$(runs CTVIS metrics_s1_ctvis.json)" "$(runs 4D-LCA metrics_s1_lca.json)" \
  "$(runs AB3DMOT metrics_s1_ab3dmot.json)" "$(runs LaGS metrics_lags.json)" \
  --keys STQ AQ STQ_1 AQ_1 mIoU IoU | tee "$OUT/table1.txt"
