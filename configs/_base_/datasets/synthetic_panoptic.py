# The synthetic world (tools/create_synthetic_data.py), the CPU demo / smoke-test dataset:
#   python tools/create_synthetic_data.py --out data/synthetic --scenes 16 --frames 8 --val-scenes 4 \
#       --seed 0 --grid 40 40 8 --range -8 -8 -1 8 8 2.2 --image-size 64 112 --pedestrian-gap 8 20
# (`make data`): 0.4 m voxels, the paper's, over a 16 x 16 x 3.2 m window around the ego.
# Same dataset class, transforms and layout as nuScenes; grid and images are small.
_base_ = ['./occ3d_nuscenes_panoptic.py']

data_root = 'data/synthetic/'
occ_range = [-8.0, -8.0, -1.0, 8.0, 8.0, 2.2]
grid_shape = (40, 40, 8)
image_size = (64, 112)
depth_range = (0.5, 45.0)
backend_args = None
camera_names = {{_base_.camera_names}}  # the nuScenes rig

# The synthetic world's labels live in the LiDAR frame.
grid_frame = 'lidar'
load_points = dict(type='LoadPointsFromFile', coord_type='LIDAR', load_dim=5, use_dim=5)
load_images = dict(type='LaGSLoadMultiViewImages', camera_names=camera_names)
train_image_aug = dict(
    type='LaGSImageAug',
    final_size=image_size,
    resize_range=(0.95, 1.1),
    flip_prob=0.5,
    rotate_range=(-5.4, 5.4),
)
depth_targets = dict(type='LaGSPointsToDepth', depth_range=depth_range)
load_occ_gt = dict(type='LaGSLoadOccPanopticGT', grid_shape=grid_shape)
to_grid_frame = dict(type='LaGSGridFrame', frame=grid_frame)
_shared_pack = {{_base_.pack_inputs}}
train_pipeline = [
    load_points,
    load_images,
    train_image_aug,
    depth_targets,
    load_occ_gt,
    to_grid_frame,
    _shared_pack,
]
# The rendered images already have the network's size: no test-time resize.
test_pipeline = [load_points, load_images, depth_targets, load_occ_gt, to_grid_frame, _shared_pack]
# Clips without augmentation: no per-clip draw (clip_shared_aug) to share.
clip_train_dataset = dict(num_frames=3, clip_shared_aug=False, pipeline=test_pipeline)
train_dataloader = dict(
    num_workers=0,
    persistent_workers=False,
    dataset=dict(data_root=data_root, ann_file='synthetic_infos_train.pkl', pipeline=train_pipeline),
)
val_dataloader = dict(
    num_workers=0,
    persistent_workers=False,
    dataset=dict(data_root=data_root, ann_file='synthetic_infos_val.pkl', pipeline=test_pipeline),
)
test_dataloader = val_dataloader
