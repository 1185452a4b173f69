"""tests/training runs on tests/model's tiny network and tiny generated scene (defined once there)."""

from __future__ import annotations

import pytest

from histrackmap.model.config import ModelConfig
from tests.model.conftest import TinyScene, config, make_cameras, tiny_scene  # noqa: F401 - fixtures


@pytest.fixture
def frame_cache(tiny_scene: TinyScene, config: ModelConfig):  # noqa: ANN201, F811 - pytest fixtures by name
    """The tiny scene's frames as the training loop reads them (a `SceneFrameCache` for `config`)."""
    from histrackmap.training.data import SceneFrameCache, TrainingScene

    return SceneFrameCache([TrainingScene.load(tiny_scene.extracted / "tiny-0001")], tiny_scene.dataroot, config)

