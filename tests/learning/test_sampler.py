"""Loading demonstrations, the episode split and sequence sampling with its padding."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.learning.synth import write_dataset
from vista_rt.learning.data import DatasetError, Demonstrations, SequenceSampler, load_demonstrations, split_episodes
from vista_rt.policy.variants import get_variant


def coded(lengths: list[int]) -> Demonstrations:
    """Every value encodes its row: state/action/c_t = row, VDF = row, clouds = row."""
    n = sum(lengths)
    rows = np.arange(n, dtype=np.float32)
    action = np.repeat(rows[:, None], 8, axis=1)
    action[:, 7] = 1000 + rows  # increments, non-zero everywhere inside an episode
    arrays = {
        "point_cloud": np.broadcast_to(rows[:, None, None], (n, 5, 6)).copy(),
        "wrist_point_cloud": np.broadcast_to(rows[:, None, None], (n, 3, 6)).copy(),
        "state": np.repeat(rows[:, None], 7, axis=1),
        "action": action,
        "vdf": np.broadcast_to(rows[:, None, None], (n, 4, 4)).copy(),
        "c_t": rows.copy(),
    }
    return Demonstrations(Path("coded"), "grasping", arrays, np.cumsum(lengths).astype(np.int64))


def sampler(demos: Demonstrations, episodes: list[int], variant: str = "vista", **kw: int) -> SequenceSampler:
    args = {"horizon": 6, "n_obs_steps": 2, "vdf_horizon": 3, **kw}
    return SequenceSampler(demos, episodes, get_variant(variant), **args)


def test_every_row_is_an_anchor_and_short_episodes_yield_samples() -> None:
    demos = coded([10, 3, 1])
    s = sampler(demos, [0, 1, 2])
    assert len(s) == 14
    assert len(sampler(demos, [2])) == 1  # a one-row episode, shorter than the horizon


def test_obs_repeat_the_first_row_and_actions_pad_by_kind() -> None:
    demos = coded([10, 3])
    s = sampler(demos, [1])  # rows 10, 11, 12
    b = s.sample([0, 1, 2])
    assert b["state"][:, :, 0].tolist() == [[10, 10], [10, 11], [11, 12]]
    assert b["point_cloud"][:, :, 0, 0].tolist() == [[10, 10], [10, 11], [11, 12]]
    assert b["point_cloud"].shape == (3, 2, 5, 3)  # xyz only by default
    assert b["vdf"][:, :, 0, 0].tolist() == [[10, 10, 10], [10, 10, 11], [10, 11, 12]]
    assert b["c_t"].tolist() == [[10, 10, 10], [10, 10, 11], [10, 11, 12]]
    # actions: rows k-1 .. k+4; pose edge-padded at both ends, the increment zero outside
    act = b["action"]
    assert act.shape == (3, 6, 7)
    assert act[0, :, 0].tolist() == [10, 10, 11, 12, 12, 12]
    assert act[0, :, 6].tolist() == [0, 1010, 1011, 1012, 0, 0]
    assert act[2, :, 6].tolist() == [1011, 1012, 0, 0, 0, 0]
    assert act[1, 1, 0] == 11  # index n_obs_steps - 1 is the action of the newest observation's tick


def test_absolute_variants_train_on_the_width_edge_padded() -> None:
    demos = coded([4])
    b = sampler(demos, [0], "vista-abs").sample([3])
    assert b["action"][0, :, 6].tolist() == [2, 3, 3, 3, 3, 3]  # column 6 (width) repeats
    assert "wrist_point_cloud" not in b and "vdf" in b


def test_keys_follow_the_variant() -> None:
    demos = coded([5])
    assert set(sampler(demos, [0], "dp3").sample([0])) == {"point_cloud", "state", "action"}
    wrist = sampler(demos, [0], "dp3-wrist", cloud_channels=6).sample([0])
    assert set(wrist) == {"point_cloud", "wrist_point_cloud", "state", "action"}
    assert wrist["wrist_point_cloud"].shape == (1, 2, 3, 6)


def test_split_is_seeded_disjoint_and_keeps_a_training_episode() -> None:
    train, val = split_episodes(20, 0.1, seed=3)
    assert len(val) == 2 and sorted(train + val) == list(range(20))
    assert split_episodes(20, 0.1, seed=3) == (train, val)
    assert split_episodes(20, 0.1, seed=4) != (train, val)
    assert split_episodes(2, 0.1, 0)[1] != [] and len(split_episodes(2, 0.1, 0)[0]) == 1
    assert split_episodes(1, 0.5, 0) == ([0], [])
    assert split_episodes(5, 0.0, 0) == ([0, 1, 2, 3, 4], [])


def test_loading_takes_the_first_k_episodes_and_checks_the_inputs(tmp_path: Path) -> None:
    path = write_dataset(tmp_path / "ds", lengths=(5, 6, 7), wrist=False)
    demos = load_demonstrations(path, get_variant("vista"), demos=2, task="grasping")
    assert demos.n_episodes == 2 and demos.available == 3
    assert demos.episode_ends.tolist() == [5, 11] and demos.arrays["state"].shape == (11, 7)
    assert set(demos.arrays) == {"point_cloud", "state", "vdf", "c_t", "action"}
    assert demos.convert_options()["points"] == 32
    assert demos.content_hash() != load_demonstrations(path, get_variant("vista")).content_hash()
    with pytest.raises(DatasetError, match=r"--demos 4: dataset .* has 3 episodes"):
        load_demonstrations(path, get_variant("vista"), demos=4)
    with pytest.raises(DatasetError, match="holds grasping demonstrations, not calligraphy"):
        load_demonstrations(path, get_variant("vista"), task="calligraphy")
    with pytest.raises(DatasetError, match="variant dp3-wrist needs data/wrist_point_cloud"):
        load_demonstrations(path, get_variant("dp3-wrist"))
    with pytest.raises(DatasetError, match="variant tdf-dm needs data/tactile"):
        load_demonstrations(path, get_variant("tdf-dm"))
    with pytest.raises(DatasetError, match="does not exist"):
        load_demonstrations(tmp_path / "nope", get_variant("vista"))


def test_tactile_images_become_channel_first_floats(tmp_path: Path) -> None:
    path = write_dataset(tmp_path / "ds", lengths=(6,), tactile=(8, 12))
    demos = load_demonstrations(path, get_variant("tdf-dm"))
    b = sampler(demos, [0], "tdf-dm").sample([5])
    assert b["tactile"].shape == (1, 2, 3, 8, 12) and b["tactile"].dtype == np.float32
    assert b["tactile"].min() >= 0.0 and b["tactile"].max() <= 1.0 and b["tactile"].max() > 0
