# Occ3D-Waymo with TrackOcc's instances (pano_voxel04); `mask_camera & infov` is the evaluation mask.
_base_ = ['./occ3d_nuscenes_panoptic.py']

dataset_type = 'Occ3DPanopticWaymoDataset'
data_root = 'data/waymo/'
camera_names = ['CAM_FRONT', 'CAM_FRONT_LEFT', 'CAM_FRONT_RIGHT', 'CAM_SIDE_LEFT', 'CAM_SIDE_RIGHT']
num_classes = 16
image_size = (256, 704)  # the paper's Waymo resolution
grid_shape = (200, 200, 16)
depth_range = (1.0, 45.0)
backend_args = None

# Occ3D-Waymo labels live in the LiDAR (= vehicle) frame.
grid_frame = 'lidar'

# The steps that differ from nuScenes; the others are nuScenes' own.
# Waymo points carry 6 values (x, y, z, intensity, elongation, timestamp).
load_points = dict(
    type='LoadPointsFromFile', coord_type='LIDAR', load_dim=6, use_dim=5, backend_args=backend_args
)
# As the release's loader: the 1920 x 886 side images are stretched to the front cameras' 1920 x 1280
# (antialiased bilinear, cam2img rows 0 / 1 scaled alike) before the crop.
load_images = dict(
    type='LaGSLoadMultiViewImages',
    camera_names=camera_names,
    backend_args=backend_args,
    resize_to=(1280, 1920),
)
# The release's transform as for nuScenes (see there): RandomScaleAndCropImages(size=[256, 704],
# scale=[0.345, 0.41], h_offset=[1.0, 1.0]) for training, ScaleAndCropImages(size=[256, 704],
# h_offset=1.0) for testing (1920 x 1280 -> 704 x 256 keeps the bottom 698 rows).
release_image_geometry = dict(geometry='crop_resize', antialias=True, intrinsics_convention='corner')
train_image_aug = dict(
    type='LaGSImageAug',
    final_size=image_size,
    resize_range=(0.345, 0.41),
    h_offset_range=(1.0, 1.0),
    flip_prob=0.5,
    rotate_range=(-5.4, 5.4),
    share_across_cameras=('crop', 'flip'),
    **release_image_geometry,
)
test_image_aug = dict(
    type='LaGSImageAug', final_size=image_size, test_mode=True, test_h_offset=1.0, **release_image_geometry
)
load_occ_gt = dict(
    type='LaGSLoadOccPanopticGT', grid_shape=grid_shape, num_classes=num_classes, backend_args=backend_args
)
to_grid_frame = dict(type='LaGSGridFrame', frame=grid_frame)
_shared_depth = {{_base_.depth_targets}}
_shared_drop = {{_base_.drop_invisible_instances}}
_shared_pack = {{_base_.pack_inputs}}
train_pipeline = [
    load_points,
    load_images,
    train_image_aug,
    _shared_depth,
    load_occ_gt,
    to_grid_frame,
    _shared_drop,
    _shared_pack,
]
test_pipeline = [
    load_points,
    load_images,
    test_image_aug,
    _shared_depth,
    load_occ_gt,
    to_grid_frame,
    _shared_pack,
]
# Stage 2: the stage-1 random scale / crop without flip and rotation, one draw per clip, labels
# filtered (see nuScenes).
clip_image_aug = dict(train_image_aug, flip_prob=0.0, rotate_range=(0.0, 0.0))
clip_train_pipeline = [clip_image_aug if step is train_image_aug else step for step in train_pipeline]
clip_train_dataset = dict(num_frames=3, clip_shared_aug=True, pipeline=clip_train_pipeline)
train_dataloader = dict(
    dataset=dict(
        type=dataset_type, data_root=data_root, ann_file='waymo_infos_train.pkl', camera_names=camera_names,
        pipeline=train_pipeline,
    )
)  # fmt: skip
val_dataloader = dict(
    dataset=dict(
        type=dataset_type, data_root=data_root, ann_file='waymo_infos_val.pkl', camera_names=camera_names,
        pipeline=test_pipeline,
    )
)  # fmt: skip
test_dataloader = val_dataloader

# What a model needs to know of this dataset (a full config plugs it in: `model = {{_base_.waymo_model}}`);
# the coarse stream's camera embedding (num_cams=6) covers the 5 Waymo cameras.
waymo_free_label = 15
# Instance logit k is class waymo_thing_classes[k]: the release's Waymo detection order (vehicle,
# pedestrian, cyclist; config/data/labels/detection/waymo.yaml) mapped by name to Occ3D-Waymo ids.
waymo_thing_classes = (1, 2, 4)  # vehicle, pedestrian, cyclist
# The release weights the Waymo classes (its voxel and Gaussian semantic losses; free last).
waymo_class_weights = [
    21.996729830048952, 7.504469780801267, 10.597629961083673, 12.18107968968811, 15.143940258446506,
    13.035521328502758, 9.861234292376812, 13.64431851057796, 15.121236434460473, 21.996729830048952,
    6.201671013759701, 5.7420517938838325, 9.768712859518626, 3.4607400626606317, 4.152268220983671, 1.0,
]  # fmt: skip
waymo_model = dict(
    grid=dict(frame=grid_frame),
    encoder=dict(
        num_classes=num_classes,
        free_class=waymo_free_label,
        merge=dict(num_classes=num_classes),
        loss_semantic=dict(class_weight=waymo_class_weights),
        loss_voxel=dict(num_classes=num_classes, class_weight=waymo_class_weights),
    ),
    decoder=dict(
        thing_classes=waymo_thing_classes,
        stuff_classes=(0, 3, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14),
        free_label=waymo_free_label,
        semantic_classes=tuple(range(num_classes)),  # released: semantic queries over every class
    ),
)
_waymo_metric = dict(
    type='Occ4DPanopticMetric',
    num_classes=num_classes,
    free_label=waymo_free_label,
    thing_classes=waymo_thing_classes,
)
val_evaluator = dict(**_waymo_metric, regions=('visible',))
test_evaluator = dict(**_waymo_metric, regions=('visible', 'occupied'))
