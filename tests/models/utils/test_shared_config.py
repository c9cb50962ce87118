"""inject_shared: set where absent, equal values pass, conflicts and unknown keys raise, '?' keys skip."""

import pytest
import torch

import lags  # noqa: F401  (registration)
from lags.models.layers import LaGSMultiViewDeformableCrossAttention
from lags.models.utils import inject_shared
from lags.structures import GridSpec


class _Takes:
    """Stand-in module taking embed_dims and grid (passed by class: nothing is registered)."""

    def __init__(self, embed_dims: int = 8, grid=None, num_points: int = 4) -> None:
        pass


class _TakesAnything:
    def __init__(self, **kwargs) -> None:
        pass


GRID = GridSpec((0.0, 0.0, 0.0, 2.0, 2.0, 1.0), (0.5, 0.5, 0.5))


def test_sets_values_the_config_leaves_out_and_does_not_modify_it():
    cfg = dict(type=_Takes, num_points=2)
    out = inject_shared(cfg, embed_dims=16, grid=GRID)
    assert out == dict(type=_Takes, num_points=2, embed_dims=16, grid=GRID)
    assert cfg == dict(type=_Takes, num_points=2), 'the input config was modified'
    assert out['grid'] is GRID


def test_equal_values_in_the_config_are_accepted():
    out = inject_shared(dict(type=_Takes, embed_dims=16, grid=GRID), embed_dims=16, grid=GRID)
    assert out['embed_dims'] == 16 and out['grid'] == GRID
    # Lists and tuples of equal items compare equal (configs hold lists).
    out = inject_shared(dict(type=_Takes, num_points=[1, 2]), num_points=(1, 2))
    assert out['num_points'] == (1, 2)


def test_a_conflicting_value_raises_naming_module_key_and_both_values():
    msg = '_Takes: embed_dims=32 in its config conflicts with the shared value 16'
    with pytest.raises(ValueError, match=msg):
        inject_shared(dict(type=_Takes, embed_dims=32), embed_dims=16)
    msg = "LaGSMultiViewDeformableCrossAttention: num_levels=2 .* 1; remove 'num_levels'"
    with pytest.raises(ValueError, match=msg):
        inject_shared(dict(type='LaGSMultiViewDeformableCrossAttention', num_levels=2), num_levels=1)


def test_a_key_the_module_does_not_take_raises_type_error():
    with pytest.raises(
        TypeError, match=r"LaGSMultiViewDeformableCrossAttention does not take the shared value 'grid'"
    ):
        inject_shared(dict(type='LaGSMultiViewDeformableCrossAttention'), embed_dims=8, grid=GRID)
    # A module with **kwargs takes every key.
    assert inject_shared(dict(type=_TakesAnything), grid=GRID)['grid'] is GRID


def test_optional_keys_are_skipped_where_not_taken_and_set_where_taken():
    out = inject_shared(dict(type='LaGSMultiViewDeformableCrossAttention'), embed_dims=8, **{'?grid': GRID})
    assert out == dict(type='LaGSMultiViewDeformableCrossAttention', embed_dims=8)
    out = inject_shared(dict(type=_Takes), **{'?grid': GRID})
    assert out == dict(type=_Takes, grid=GRID) and '?grid' not in out
    with pytest.raises(ValueError, match='conflicts'):  # optional does not mean unchecked
        inject_shared(dict(type=_Takes, embed_dims=4), **{'?embed_dims': 8})


def test_default_type_and_missing_or_unknown_types():
    assert inject_shared(None, 'LaGSMultiViewDeformableCrossAttention', embed_dims=8) == dict(
        type='LaGSMultiViewDeformableCrossAttention', embed_dims=8
    )
    out = inject_shared(dict(num_points=2), 'LaGSMultiViewDeformableCrossAttention')
    assert out == dict(type='LaGSMultiViewDeformableCrossAttention', num_points=2)
    assert inject_shared(dict(type=_Takes), 'LaGSMultiViewDeformableCrossAttention')['type'] is _Takes
    with pytest.raises(ValueError, match='has no "type"'):
        inject_shared(dict(embed_dims=8), embed_dims=8)
    with pytest.raises(KeyError, match='NoSuchModule'):
        inject_shared(dict(type='NoSuchModule'), embed_dims=8)


def test_the_result_builds_the_module():
    from mmdet3d.registry import MODELS

    cfg = inject_shared(
        dict(num_heads=2, num_points=2), 'LaGSMultiViewDeformableCrossAttention', embed_dims=8
    )
    sca = MODELS.build(cfg)
    assert isinstance(sca, LaGSMultiViewDeformableCrossAttention) and sca.embed_dims == 8


class _NoConstructor(torch.nn.Module):
    """A parameter-free module with nn.Module's own constructor (its **kwargs take nothing)."""


def test_a_module_without_its_own_constructor_takes_no_shared_value():
    assert inject_shared(dict(type=_NoConstructor), **{'?embed_dims': 8}) == dict(type=_NoConstructor)
    with pytest.raises(TypeError, match="does not take the shared value 'embed_dims'"):
        inject_shared(dict(type=_NoConstructor), embed_dims=8)
    # the SGE encoder's compensation slot: the parameter-free identity gets no embed_dims
    assert inject_shared(dict(type='LaGSIdentityEMC'), **{'?embed_dims': 8}) == dict(type='LaGSIdentityEMC')
    assert inject_shared(None, 'LaGSFeatureAwareEMC', **{'?embed_dims': 8})['embed_dims'] == 8
