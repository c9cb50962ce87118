# SGE ablation (the release's ablation nuscenes-f1p7-prune_hybrid_topk, pruning/hybrid-topk): the
# 6144 kept Gaussians are the deterministic top-k of max(rank(opacity), rank(confidence)) instead
# of a weighted draw without replacement.
_base_ = ['../sge_v99_8xb1-12e_occ3d-nus-panoptic-f1p7.py']

model = dict(encoder=dict(pruning=dict(random_topk=False)))
