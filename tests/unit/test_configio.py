"""Config loading: one line per problem, overrides, round trip, and config.yaml == defaults."""

from __future__ import annotations

from pathlib import Path
from typing import Any, get_args

import pytest
import yaml

from hw.config import SimArmConfig
from vista_rt.config import Config, RuntimeConfig, TaskConfig
from vista_rt.configio import (
    ConfigError,
    apply_override,
    config_tree,
    dump_config,
    load_config,
    parse_override,
    read_config_file,
)

ROOT = Path(__file__).resolve().parents[2]


def problems(*overrides: str, path: Path | None = None) -> list[str]:
    with pytest.raises(ConfigError) as info:
        load_config(path, list(overrides))
    lines = str(info.value).splitlines()
    assert list(info.value.problems) == lines
    return lines


@pytest.fixture(autouse=True)
def _no_local_config(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Run from an empty directory so ./config.yaml is not picked up unless a test writes one."""
    monkeypatch.chdir(tmp_path)


# ----------------------------------------------------------------------------- the brief's examples


def test_negative_rate_is_one_line_naming_key_value_and_expectation() -> None:
    assert problems("runtime.rate_hz=-5") == ["runtime.rate_hz: got -5 (expected a number > 0)"]


def test_budget_longer_than_tick_names_the_budget_key() -> None:
    assert problems("runtime.budgets.policy=0.06") == [
        "runtime.budgets.policy: 0.06 s is not shorter than the tick period 0.05 s (rate_hz = 20)"
    ]


def test_workspace_min_above_max() -> None:
    assert problems("safety.workspace.min=[-0.3,-0.5,0.5]", "safety.workspace.max=[0.3,-0.1,0.45]") == [
        "safety.workspace: min.z (0.5) is greater than max.z (0.45)"
    ]


def test_unknown_key_inside_a_backend_lists_the_known_keys_without_the_union_tag() -> None:
    keys = ", ".join(SimArmConfig.model_fields)
    assert keys.startswith("backend, limits, ")
    assert problems("hal.arm.speed=1") == [f"hal.arm.speed: unknown key (expected one of: {keys})"]


# ----------------------------------------------------------------------------- more error shapes


@pytest.mark.parametrize(
    ("overrides", "expected"),
    [
        (["hal.arm.backend=foo"], "hal.arm.backend: got 'foo' (expected one of: 'sim', 'ur3')"),
        (["hal.cameras.wrist.width=x"], "hal.cameras.wrist.width: got 'x' (expected an integer)"),
        (["hal.cameras.global.width=8"], "hal.cameras.global.width: got 8 (expected an integer >= 16)"),
        (["safety.workspace.min=[0,0]"], "safety.workspace.min: got [0, 0] (expected 3 values)"),
        (["safety.workspace.min=[0,0,0,0]"], "safety.workspace.min: got [0, 0, 0, 0] (expected 3 values)"),
        (["runtime.time_mode=fast"], "runtime.time_mode: got 'fast' (expected one of: 'lockstep', 'realtime')"),
        (["seed=2.5"], "seed: got 2.5 (expected an integer)"),
        (["recorder.enabled=maybe"], "recorder.enabled: got 'maybe' (expected true or false)"),
        (["safety=5"], "safety: got 5 (expected a mapping of keys)"),
        (["hal.arm.backend=ur3"], "hal.arm.host: missing (a value is required)"),
        (
            ["hal.gripper.width_min=0.1", "hal.gripper.width_max=0.05"],
            "hal.gripper: width_min (0.1) must be smaller than width_max (0.05)",
        ),
        (
            ["safety.max_tcp_speed=2"],
            "safety.max_tcp_speed: 2 exceeds the arm's limit hal.arm.limits.max_tcp_speed (1)",
        ),
        (
            ["hal.sim.faults=[{kind: nope}]"],
            "hal.sim.faults[0].kind: got 'nope' (expected one of: 'camera_stop', 'camera_freeze', "
            "'arm_disconnect', 'arm_protective_stop', 'gripper_timeout', 'device_hang', 'physics_blowup')",
        ),
        (["hal.foo.bar=1"], "hal.foo: unknown key (expected one of: arm, gripper, cameras, sim)"),
        (["runtime.rate_hz.x=1"], "runtime.rate_hz: is a value (20), not a section; cannot set runtime.rate_hz.x"),
    ],
)
def test_error_lines(overrides: list[str], expected: str) -> None:
    assert problems(*overrides) == [expected]


def test_several_problems_give_one_line_each() -> None:
    lines = problems("runtime.rate_hz=-5", "seed=-1", "task.name=juggling")
    assert lines == [
        "runtime.rate_hz: got -5 (expected a number > 0)",
        "task.name: got 'juggling' (expected one of: 'grasping', 'cap-unscrewing', 'calligraphy')",
        "seed: got -1 (expected an integer >= 0)",
    ]


def test_unknown_key_in_a_file_is_refused(tmp_path: Path) -> None:
    f = tmp_path / "c.yaml"
    f.write_text("runtime:\n  rate_hz: 20\n  ratehz: 30\n")
    keys = ", ".join(RuntimeConfig.model_fields)
    assert keys.startswith("rate_hz, time_mode, budgets, ")
    assert problems(path=f) == [f"runtime.ratehz: unknown key (expected one of: {keys})"]


# ----------------------------------------------------------------------------- files


def test_missing_file_is_one_line(tmp_path: Path) -> None:
    assert problems(path=tmp_path / "nope.yaml") == [f"config file not found: {tmp_path / 'nope.yaml'}"]


def test_invalid_yaml_names_the_line(tmp_path: Path) -> None:
    f = tmp_path / "bad.yaml"
    f.write_text("runtime:\n  rate_hz: 20\n  budgets: [1, 2\nsafety: {}\n")
    (line,) = problems(path=f)
    assert line.startswith(f"{f}:4: invalid YAML: ")


def test_duplicate_key_is_refused_with_its_line(tmp_path: Path) -> None:
    f = tmp_path / "dup.yaml"
    f.write_text("seed: 1\nruntime:\n  rate_hz: 20\n  rate_hz: 10\n")
    (line,) = problems(path=f)
    assert line == f"{f}:4: invalid YAML: duplicate key 'rate_hz' (each key may appear once per section)"


def test_top_level_must_be_a_mapping(tmp_path: Path) -> None:
    f = tmp_path / "list.yaml"
    f.write_text("- 1\n- 2\n")
    assert problems(path=f) == [f"{f}: expected a mapping of sections at the top level, got a list"]


def test_empty_file_means_defaults(tmp_path: Path) -> None:
    f = tmp_path / "empty.yaml"
    f.write_text("# nothing\n")
    assert load_config(f) == Config()


def test_default_path_is_the_local_config_yaml(tmp_path: Path) -> None:
    assert load_config(None) == Config()
    (tmp_path / "config.yaml").write_text("seed: 7\n")
    assert load_config(None).seed == 7


# ----------------------------------------------------------------------------- overrides


@pytest.mark.parametrize(
    ("item", "key", "value"),
    [
        ("runtime.rate_hz=30", "runtime.rate_hz", 30),
        ("safety.workspace.min=[-0.3,-0.5,0.0]", "safety.workspace.min", [-0.3, -0.5, 0.0]),
        ("hal.cameras.wrist=null", "hal.cameras.wrist", None),
        ("task.name=cap-unscrewing", "task.name", "cap-unscrewing"),
        ("recorder.enabled=false", "recorder.enabled", False),
        ("policy.name=runs/a=b.ckpt", "policy.name", "runs/a=b.ckpt"),
        ("perception.calibration_file=", "perception.calibration_file", None),
    ],
)
def test_parse_override(item: str, key: str, value: Any) -> None:
    assert parse_override(item) == (key, value)


@pytest.mark.parametrize(
    ("item", "expected"),
    [
        ("runtime.rate_hz", "--set 'runtime.rate_hz': expected key.path=value, e.g. runtime.rate_hz=30"),
        ("=3", "--set '=3': expected key.path=value, e.g. runtime.rate_hz=30"),
        ("a..b=1", "--set 'a..b=1': 'a..b' is not a key path (expected names joined by dots)"),
    ],
)
def test_bad_override_syntax(item: str, expected: str) -> None:
    assert problems(item) == [expected]


def test_override_value_with_bad_yaml() -> None:
    (line,) = problems("safety.workspace.min=[1,")
    assert line.startswith("--set safety.workspace.min: value '[1,' is not valid YAML (")


def test_overrides_apply_on_top_of_the_file_and_keep_sibling_keys(tmp_path: Path) -> None:
    f = tmp_path / "c.yaml"
    f.write_text("seed: 3\nruntime: {rate_hz: 10}\n")
    cfg = load_config(f, ["hal.cameras.wrist.fps=15", "seed=4", "safety.workspace.min=[-0.3,-0.5,0.0]"])
    assert cfg.seed == 4
    assert cfg.runtime.rate_hz == 10
    wrist = cfg.hal.cameras.wrist
    assert wrist is not None and wrist.fps == 15
    assert (wrist.width, wrist.height) == (424, 240)  # the wrist default, not the class default
    assert cfg.safety.workspace.min == (-0.3, -0.5, 0.0)


def test_null_camera_and_python_alias() -> None:
    cfg = load_config(None, ["hal.cameras.wrist=null", "hal.cameras.global_.width=640"])
    assert cfg.hal.cameras.wrist is None
    assert cfg.hal.cameras.global_.width == 640


def test_setting_a_key_inside_a_null_section_starts_from_its_default() -> None:
    cfg = load_config(None, ["hal.cameras.wrist=null", "hal.cameras.wrist.fps=10"])
    wrist = cfg.hal.cameras.wrist
    assert wrist is not None and (wrist.width, wrist.fps) == (424, 10)


def test_later_override_wins_and_updates_win_over_overrides() -> None:
    cfg = load_config(None, ["seed=1", "seed=2"], updates={"episodes": 3})
    assert (cfg.seed, cfg.episodes) == (2, 3)
    assert load_config(None, ["seed=1"], updates={"seed": 9}).seed == 9


def test_switching_backend_drops_keys_the_new_backend_lacks() -> None:
    tree = config_tree(Config())
    apply_override(tree, "hal.arm.backend", "ur3")
    assert set(tree["hal"]["arm"]) == {"backend", "limits"}
    apply_override(tree, "hal.arm.host", "127.0.0.1")
    assert tree["hal"]["arm"]["host"] == "127.0.0.1"


def test_list_items_by_index() -> None:
    cfg = load_config(None, ["hal.sim.faults=[{kind: camera_stop, target: wrist}]", "hal.sim.faults.0.at_s=2.5"])
    assert cfg.hal.sim.faults[0].at_s == 2.5
    assert problems("hal.sim.faults.3.at_s=1") == ["hal.sim.faults: index 3 is out of range (the list has 0 items)"]


def test_force_sim_replaces_real_backends_keeping_shared_settings(tmp_path: Path) -> None:
    f = tmp_path / "real.yaml"
    f.write_text(
        "runtime: {time_mode: realtime}\n"
        "hal:\n"
        "  arm: {backend: ur3, host: 127.0.0.1, limits: {max_tcp_speed: 0.5}}\n"
        "  gripper: {backend: dynamixel, port: 'loop://', width_max: 0.07}\n"
        "  cameras:\n"
        "    global: {backend: realsense, serial: '123', width: 640, height: 480}\n"
        "    wrist: null\n"
    )
    real = load_config(f)
    assert not real.hal.is_sim
    sim = load_config(f, force_sim=True)
    assert sim.hal.is_sim
    assert sim.hal.arm.limits.max_tcp_speed == 0.5
    assert sim.hal.gripper.width_max == 0.07
    assert (sim.hal.cameras.global_.width, sim.hal.cameras.global_.serial) == (640, "123")


# ----------------------------------------------------------------------------- dump and config.yaml


def test_dump_round_trips(tmp_path: Path) -> None:
    cfg = load_config(
        None,
        [
            "runtime.rate_hz=10",
            "hal.cameras.wrist=null",
            "hal.sim.faults=[{kind: camera_freeze, target: global, at_s: 0.5}]",
            "perception.calibration_file=cal/noise.json",
            "policy.tcp_to_fingertip=0.17",
        ],
    )
    text = dump_config(cfg)
    assert "global:" in text and "global_" not in text
    f = tmp_path / "dumped.yaml"
    f.write_text(text)
    assert load_config(f) == cfg
    assert dump_config(load_config(f)) == text


def test_repository_config_yaml_is_exactly_the_defaults() -> None:
    assert load_config(ROOT / "config.yaml") == Config()


def _leaf_paths(tree: Any, prefix: str = "") -> set[str]:
    if isinstance(tree, dict) and tree:
        out: set[str] = set()
        for k, v in tree.items():
            out |= _leaf_paths(v, f"{prefix}.{k}" if prefix else str(k))
        return out
    return {prefix}


def test_repository_config_yaml_spells_out_every_key_with_a_comment() -> None:
    data = read_config_file(ROOT / "config.yaml")
    assert _leaf_paths(data) == _leaf_paths(config_tree(Config()))
    text = (ROOT / "config.yaml").read_text()
    for section in config_tree(Config()):
        assert f"\n{section}:" in text
    # every key with a value carries a comment (units, range or meaning)
    uncommented = [
        line
        for line in text.splitlines()
        if ":" in line and not line.lstrip().startswith("#") and "#" not in line and not line.rstrip().endswith(":")
    ]
    assert uncommented == []


def test_cli_task_choices_match_the_config() -> None:
    from vista_rt.cli import TASKS

    assert get_args(TaskConfig.model_fields["name"].annotation) == TASKS


def test_config_yaml_parses_with_plain_safe_load() -> None:
    assert isinstance(yaml.safe_load((ROOT / "config.yaml").read_text()), dict)
