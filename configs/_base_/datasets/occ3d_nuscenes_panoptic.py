# Occ3D-nuScenes 4D panoptic occupancy (infos from `tools/create_data.py nuscenes`).
# Stage 1 trains on single frames with image augmentation; stage 2 trains on 3-frame clips with one
# random scale / crop per clip and neither flips nor rotations (`clip_train_dataset`).
dataset_type = 'Occ3DPanopticNuScenesDataset'
data_root = 'data/nuscenes/'
occ_range = [-40.0, -40.0, -1.0, 40.0, 40.0, 5.4]
grid_shape = (200, 200, 16)
camera_names = [
    'CAM_FRONT',
    'CAM_FRONT_RIGHT',
    'CAM_FRONT_LEFT',
    'CAM_BACK',
    'CAM_BACK_LEFT',
    'CAM_BACK_RIGHT',
]
num_classes = 18
image_size = (320, 800)  # network input (H, W), the paper's nuScenes resolution
depth_range = (1.0, 45.0)
backend_args = None

# Occ3D-nuScenes labels live in the ego frame (tools/create_data.py nuscenes --occ-frame ego); the
# model's `grid.frame` must match (the nuScenes stage-1 configs set it).
grid_frame = 'ego'

# Pipeline steps, named so that other datasets (Occ3D-Waymo) reuse the ones they share.
load_points = dict(
    type='LoadPointsFromFile', coord_type='LIDAR', load_dim=5, use_dim=5, backend_args=backend_args
)
# Images load as B, G, R (mmcv), the order the released network sees (model.data_preprocessor).
load_images = dict(type='LaGSLoadMultiViewImages', camera_names=camera_names, backend_args=backend_args)
# The release's image transform (its RandomScaleAndCropImages / ScaleAndCropImages on torchvision's
# antialiased resized_crop): a box of image_size / scale source pixels, bottom-aligned (h_offset 1.0),
# at a random column in training and centred at test time, resized to the network input, with K' in
# the release's pixel-corner convention. Test: 1600 x 900 -> 800 x 320 keeps the bottom 640 rows.
# Training draws one scale / crop and one flip per sample (shared by all cameras); each camera
# rotates by its own angle.
release_image_geometry = dict(geometry='crop_resize', antialias=True, intrinsics_convention='corner')
train_image_aug = dict(
    type='LaGSImageAug',
    final_size=image_size,
    resize_range=(0.47, 0.625),
    h_offset_range=(1.0, 1.0),
    flip_prob=0.5,
    rotate_range=(-5.4, 5.4),
    share_across_cameras=('crop', 'flip'),
    **release_image_geometry,
)
test_image_aug = dict(
    type='LaGSImageAug', final_size=image_size, test_mode=True, test_h_offset=1.0, **release_image_geometry
)
depth_targets = dict(type='LaGSPointsToDepth', depth_range=depth_range)
load_occ_gt = dict(
    type='LaGSLoadOccPanopticGT', grid_shape=grid_shape, num_classes=num_classes, backend_args=backend_args
)
to_grid_frame = dict(type='LaGSGridFrame', frame=grid_frame)
# The release rebuilds the voxel instance ids from ALL annotated boxes of the frame, in training and
# at evaluation (its occupancy.BuildInstanceLabels): closed voxel-cube / box overlap per class; one box
# -> it; several -> the smallest extent-scaled distance; none -> the nearest box within 100 m, else no
# instance (docs/data.md). It runs in the grid frame, before any box filter.
build_instance_labels = dict(
    type='LaGSBuildInstanceLabels', thing_classes=list(range(1, 11)), max_distance=100.0
)
# Training drops the boxes whose instance owns no camera-visible voxel, and resamples a frame left
# without boxes (the release's DropLabelsWithoutOccupancy(mask=camera) + DropSamplesWithoutGtBoxes).
drop_invisible_instances = dict(
    type='LaGSDropInstancesWithoutOccupancy', mask_key='mask_camera', min_voxels=1, drop_empty=True
)
pack_inputs = dict(type='LaGSPackOccInputs')

train_pipeline = [
    load_points,
    load_images,
    train_image_aug,
    depth_targets,
    load_occ_gt,
    to_grid_frame,
    build_instance_labels,
    drop_invisible_instances,
    pack_inputs,
]
test_pipeline = [
    load_points,
    load_images,
    test_image_aug,
    depth_targets,
    load_occ_gt,
    to_grid_frame,
    build_instance_labels,
    pack_inputs,
]
# Stage 2 trains on 3-frame clips (`train_dataloader = dict(dataset=clip_train_dataset)`). As in the
# release, it keeps the random scale / crop of stage 1 (0.47-0.625, bottom-aligned) but neither flips
# nor rotates; the labels are filtered as in stage 1. One draw per clip: shared by all cameras, and by
# all frames through the clip's `aug_seed` (`clip_shared_aug`).
clip_image_aug = dict(train_image_aug, flip_prob=0.0, rotate_range=(0.0, 0.0))
# the training pipeline with the clip's augmentation in place of the per-sample one
clip_train_pipeline = [clip_image_aug if step is train_image_aug else step for step in train_pipeline]
clip_train_dataset = dict(num_frames=3, clip_shared_aug=True, pipeline=clip_train_pipeline)

train_dataloader = dict(
    batch_size=1,
    num_workers=4,
    persistent_workers=True,
    sampler=dict(type='DefaultSampler', shuffle=True),
    dataset=dict(
        type=dataset_type,
        data_root=data_root,
        ann_file='nuscenes_infos_train.pkl',
        num_frames=1,
        camera_names=camera_names,
        pipeline=train_pipeline,
        test_mode=False,
        backend_args=backend_args,
    ),
)
# Tracking inference is sequential: whole scenes per rank, frames in order, every frame once.
val_dataloader = dict(
    batch_size=1,
    num_workers=4,
    persistent_workers=True,
    drop_last=False,
    sampler=dict(type='LaGSSceneSequentialSampler'),
    dataset=dict(
        type=dataset_type,
        data_root=data_root,
        ann_file='nuscenes_infos_val.pkl',
        camera_names=camera_names,
        pipeline=test_pipeline,
        test_mode=True,
        backend_args=backend_args,
    ),
)
test_dataloader = val_dataloader

# Validation scores the camera-visible voxels, testing also the occupied ones.
val_evaluator = dict(type='Occ4DPanopticMetric', regions=('visible',))
test_evaluator = dict(type='Occ4DPanopticMetric', regions=('visible', 'occupied'))
