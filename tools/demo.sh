#!/usr/bin/env bash
# `make demo`: LaGS end to end on the synthetic world, on CPU.
#   1. the synthetic world (make data)        4. test LaGS and the Per-Frame baseline (same weights)
#   2. stage 1: single frames, 30 epochs      5. the baselines of Table I on the stage-1 model
#   3. stage 2: 3-frame clips + tracking, 8 ep 6. the STQ / AQ / mIoU tables side by side
#                                              7. PNG renderings of predicted panoptic voxels over time
# Outputs: work_dirs/demo/. Environment: PYTHON (default .venv/bin/python), DEMO_DIR, DATA_DIR,
# SEED (the training seed, randomness.seed; default 0: `make benchmark` runs seeds 0 and 1).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
PY="${PYTHON:-.venv/bin/python}"
OUT="${DEMO_DIR:-work_dirs/demo}"
DATA="${DATA_DIR:-data/synthetic}"
SEED="${SEED:-0}"
S1=configs/lags/lags-smoke_r18_1xb1-30e_synthetic-stage1.py
S2=configs/lags/lags-smoke_r18_1xb1-8e_synthetic-stage2.py
PF=configs/lags/lags-smoke_r18_1xb1-8e_synthetic-perframe.py
export CUDA_VISIBLE_DEVICES=-1
mkdir -p "$OUT/logs"
start=$(date +%s)
step() { printf '\n[make demo] %s (%ds)\n' "$*" "$(( $(date +%s) - start ))"; }

step "1/7 synthetic world -> $DATA"
if [ ! -f "$DATA/synthetic_infos_val.pkl" ]; then
  make --no-print-directory data DATA_DIR="$DATA"
fi
step "2/7 stage 1 (single frames, 30 epochs)"
"$PY" tools/train.py "$S1" --work-dir "$OUT/stage1" --device cpu --cfg-options "randomness.seed=$SEED" "train_dataloader.dataset.data_root=$DATA/" "val_dataloader.dataset.data_root=$DATA/" > "$OUT/logs/stage1.log" 2>&1 || { tail -n 40 "$OUT/logs/stage1.log"; exit 1; }
grep -E 'Epoch\(val\)' "$OUT/logs/stage1.log" | tail -n 1
S1_CKPT=$(cat "$OUT/stage1/last_checkpoint")  # the final checkpoint, whatever the epoch count
step "3/7 stage 2 (3-frame clips, tracking), from the stage-1 checkpoint"
"$PY" tools/train.py "$S2" --work-dir "$OUT/stage2" --device cpu --cfg-options "randomness.seed=$SEED" "load_from=$S1_CKPT" "train_dataloader.dataset.data_root=$DATA/" "val_dataloader.dataset.data_root=$DATA/" "train_cfg.val_interval=100" > "$OUT/logs/stage2.log" 2>&1 || { tail -n 40 "$OUT/logs/stage2.log"; exit 1; }
step "4/7 test: LaGS and the Per-Frame baseline"
for name in lags perframe; do
  cfg=$S2; [ "$name" = perframe ] && cfg=$PF
  "$PY" tools/test.py "$cfg" "$(cat "$OUT/stage2/last_checkpoint")" --work-dir "$OUT/test_$name" --device cpu \
    --out-metrics "$OUT/metrics_$name.json" \
    --cfg-options "test_dataloader.dataset.data_root=$DATA/" "test_evaluator.save_dir=$OUT/pred_$name" \
    > "$OUT/logs/test_$name.log" 2>&1 || { tail -n 40 "$OUT/logs/test_$name.log"; exit 1; }
done
step "5/7 Table I analogue: association baselines on the shared single-frame (stage-1) model"
# CTVIS first trains its association head on clips, the stage-1 model frozen (still the shared one).
CTVIS_TRAIN=configs/baselines/ctvis_lags-smoke_r18_synthetic-train.py
"$PY" tools/train.py "$CTVIS_TRAIN" --work-dir "$OUT/ctvis_head" --device cpu --cfg-options "randomness.seed=$SEED" "load_from=$S1_CKPT" "train_dataloader.dataset.data_root=$DATA/" "val_dataloader.dataset.data_root=$DATA/" "train_cfg.val_interval=100" > "$OUT/logs/ctvis_head.log" 2>&1 || { tail -n 40 "$OUT/logs/ctvis_head.log"; exit 1; }
BASELINES="perframe minvis ctvis lca ab3dmot"
for name in $BASELINES; do
  cfg="configs/baselines/${name}_lags-smoke_r18_synthetic.py"; ckpt="$S1_CKPT"
  [ "$name" = ctvis ] && { cfg=$CTVIS_TRAIN; ckpt="$(cat "$OUT/ctvis_head/last_checkpoint")"; }
  "$PY" tools/test.py "$cfg" "$ckpt" \
    --work-dir "$OUT/test_s1_$name" --device cpu --out-metrics "$OUT/metrics_s1_$name.json" \
    --cfg-options "test_dataloader.dataset.data_root=$DATA/" "test_evaluator.save_dir=$OUT/pred_s1_$name" \
    > "$OUT/logs/test_s1_$name.log" 2>&1 || { tail -n 40 "$OUT/logs/test_s1_$name.log"; exit 1; }
done
step "6/7 results on the synthetic validation scenes"
echo "LaGS and Per-Frame, the same stage-2 weights:"
"$PY" tools/analysis/compare_metrics.py "LaGS=$OUT/metrics_lags.json" "Per-Frame=$OUT/metrics_perframe.json" | tee "$OUT/results.txt"
echo
echo "Table I analogue (baselines on the stage-1 model, LaGS after stage 2):"
"$PY" tools/analysis/compare_metrics.py \
  "Per-Frame=$OUT/metrics_s1_perframe.json" "MinVIS=$OUT/metrics_s1_minvis.json" "CTVIS=$OUT/metrics_s1_ctvis.json" \
  "4D-LCA=$OUT/metrics_s1_lca.json" "AB3DMOT=$OUT/metrics_s1_ab3dmot.json" "LaGS=$OUT/metrics_lags.json" \
  --keys STQ AQ STQ_1 AQ_1 mIoU IoU \
  | tee "$OUT/table1.txt"
echo
echo "Tracking report (docs/tracking.md), headline rows; all rows in $OUT/track_report.txt:"
"$PY" tools/analysis/track_report.py "LaGS=$OUT/pred_lags" "Per-Frame=$OUT/pred_perframe" \
  "MinVIS=$OUT/pred_s1_minvis" "CTVIS=$OUT/pred_s1_ctvis" "4D-LCA=$OUT/pred_s1_lca" "AB3DMOT=$OUT/pred_s1_ab3dmot" \
  --ann-file "$DATA/synthetic_infos_val.pkl" --data-root "$DATA" --layout ours --out-json "$OUT/track_report.json" \
  > "$OUT/track_report.txt"
grep -E '^(car|all) (recall@0.5|precision@0.5|matched_fraction_mean|id_switches_total|tracked_precision@0.5|fresh_precision@0.5)|metric' \
  "$OUT/track_report.txt" | awk '!seen[$0]++'
step "7/7 renderings"
"$PY" tools/render_predictions.py --ann-file "$DATA/synthetic_infos_val.pkl" --data-root "$DATA" --out "$OUT/renders" \
  --pred "LaGS=$OUT/pred_lags" --pred "Per-Frame=$OUT/pred_perframe"
step "done in $(( $(date +%s) - start )) s; outputs in $OUT/"
