"""SGE's training clips (``pad_sequence_start``): one clip ends at every frame of a scene; a clip that
would begin before the scene repeats its first frame (the same token; frame 0 of the clip keeps the
``sequence_start`` flag), as the release's multi-frame loader does."""

from __future__ import annotations

from mmdet3d.registry import DATASETS
from mmengine.registry import init_default_scope

from .conftest import TINY_FRAMES, TINY_SCENES

init_default_scope('mmdet3d')


def _dataset(root: str, **kw):
    cfg = dict(
        type='Occ3DPanopticNuScenesDataset', data_root=root, ann_file='synthetic_infos_train.pkl', pipeline=[]
    )
    return DATASETS.build(dict(cfg, **kw))


def test_padded_clips_end_at_every_frame_and_repeat_the_first(tiny_world):
    num_frames = TINY_FRAMES + 2  # longer than a scene: every clip is padded
    ds = _dataset(tiny_world, num_frames=num_frames, pad_sequence_start=True)
    assert len(ds) == (TINY_SCENES - 1) * TINY_FRAMES == ds.num_samples
    for i in range(len(ds)):
        infos = [ds.get_data_info(f) for f in ds.clip_frames(i)]
        assert len(infos) == num_frames and len({f['scene_token'] for f in infos}) == 1
        idx = [f['frame_idx'] for f in infos]
        last = idx[-1]
        first = infos[0]['frame_idx']
        # padding: the scene's first frame repeated, then consecutive frames up to the clip's last
        assert idx == [first] * (num_frames - last + first) + list(range(first + 1, last + 1))
    # the last frame of the clips runs over every frame of the train scenes once
    ends = sorted(ds.clip_frames(i)[-1] for i in range(len(ds)))
    assert ends == list(range(ds.num_samples))
    # off (the default), only whole windows: none here
    assert len(_dataset(tiny_world, num_frames=num_frames)) == 0
    assert len(_dataset(tiny_world, num_frames=2)) == (TINY_SCENES - 1) * (TINY_FRAMES - 1)
    # test mode is not affected
    test = _dataset(tiny_world, num_frames=num_frames, pad_sequence_start=True, test_mode=True)
    assert [test.clip_frames(i) for i in range(len(test))] == [[i] for i in range(ds.num_samples)]
