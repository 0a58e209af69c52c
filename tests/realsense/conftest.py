from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("pyrealsense2")

from hw.realsense.softdev import SyntheticScene, record_bag

RECORDED_FRAMES = 30
RECORDED_SKIP = frozenset({7, 8})


@pytest.fixture(scope="session")
def recorded_scene() -> SyntheticScene:
    return SyntheticScene(skip=RECORDED_SKIP)


@pytest.fixture(scope="session")
def recording(tmp_path_factory: pytest.TempPathFactory, recorded_scene: SyntheticScene) -> Path:
    """A software device recorded to a .bag by rs.recorder (30 frame numbers, 7 and 8 skipped)."""
    return record_bag(tmp_path_factory.mktemp("rs") / "scene.bag", recorded_scene, RECORDED_FRAMES)
