"""Session fixtures of the inference tests: the world, one model, its online results."""

from __future__ import annotations

import pytest

from tests.apis.world import shared_inferencer, shared_online, shared_world, val_frames


@pytest.fixture(scope='session')
def world(tmp_path_factory) -> str:
    return shared_world(tmp_path_factory)


@pytest.fixture(scope='session')
def inferencer(world):
    return shared_inferencer(world)


@pytest.fixture(scope='session')
def frames(world) -> list[dict]:
    return val_frames(world)


@pytest.fixture(scope='session')
def online(world, inferencer) -> list[dict]:
    """The frames stepped one by one by a fresh inferencer over the shared model."""
    return shared_online(world)
