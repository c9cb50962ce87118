# SGE ablation (the release's ablation nuscenes-f1p7-prune_opa, pruning/opacity): no confidence;
# after the range rule, keep opacity >= 0.01, then draw 6144 weighted by opacity.
_base_ = ['../sge_v99_8xb1-12e_occ3d-nus-panoptic-f1p7.py']

model = dict(
    encoder=dict(confidence=None, pruning=dict(min_confidence=None, min_opacity=0.01, topk_score='opacity'))
)
