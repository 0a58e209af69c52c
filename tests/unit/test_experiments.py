"""tools/experiments.py: the experiment table is consistent with the tasks, variants and
datasets it names, and the report turns ``vista-rt eval`` results into tables."""

from __future__ import annotations

import importlib.util
import json
import os
import sys
from pathlib import Path
from types import ModuleType

import pytest

from vista_rt.config import Config
from vista_rt.configio import apply_override, parse_override
from vista_rt.evaluation import parse_objects
from vista_rt.policy.variants import VARIANTS
from vista_rt.tasks.base import get_task, resolve_variants
from vista_rt.tasks.disturbances import check_disturbance

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def exps() -> ModuleType:
    spec = importlib.util.spec_from_file_location("experiments", ROOT / "tools" / "experiments.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["experiments"] = mod
    spec.loader.exec_module(mod)
    return mod


def test_every_experiment_names_real_variants_datasets_objects_and_disturbances(exps: ModuleType) -> None:
    for exp in exps.EXPERIMENTS.values():
        task = get_task(exp.task)
        labels = [t.label for t in exp.trains]
        assert len(set(labels)) == len(labels), f"{exp.key}: duplicate method labels"
        for tr in exp.trains:
            assert tr.variant in VARIANTS, f"{exp.key}: unknown variant {tr.variant}"
            ds = exps.DATASETS[tr.dataset]
            assert ds.task == exp.task, f"{exp.key}: {tr.label} trains on a {ds.task} dataset"
            assert tr.demos <= ds.episodes, f"{exp.key}: {tr.label} wants {tr.demos} demos of {ds.episodes}"
            tree: dict[str, object] = {}
            for override in tr.inference:  # evaluation-only overrides: valid config keys and values
                apply_override(tree, *parse_override(override))
            Config.model_validate(tree)
        for test in exp.tests:
            assert resolve_variants(task, parse_objects(test.objects))
            check_disturbance(test.disturbance, task.name, task.disturbances())
        names = [exps.eval_name(tr, te) for tr in exp.trains for te in exp.tests]
        assert len(set(names)) == len(names)
    for ds in exps.DATASETS.values():
        assert resolve_variants(get_task(ds.task), parse_objects(ds.objects))


def test_the_report_tabulates_eval_results(exps: ModuleType, tmp_path: Path) -> None:
    exp = exps.EXPERIMENTS["grasp-single"]
    tr, test = exp.trains[0], exp.tests[1]
    d = tmp_path / exp.key / exps.eval_name(tr, test)
    d.mkdir(parents=True)
    summary = {"all": {"n": 10, "SR": 70.0, "FR": 10.0, "damage": 0.0}}
    ckpt = exps.checkpoint_dir(tmp_path, exp, tr, exps.Recipe(steps=100, lr=3e-4))
    policy = f"{tr.variant} ({ckpt.name})"
    result = {"summary": summary, "complete": True, "episodes": 10, "policy": policy}
    (d / "results.json").write_text(json.dumps(result))
    path = exps.report(tmp_path, tmp_path / "no-data", exps.Recipe(steps=100))
    text = path.read_text()
    assert f"| {tr.label} | 100 @ 3e-04 | {test.name} | 10 | 70.0 | 10.0 | 0.00 |" in text
    assert (tmp_path / exp.key / "summary.png").stat().st_size > 0
    saved = json.loads((tmp_path / "summary.json").read_text())
    assert saved[exp.key]["results"][tr.label][test.name]["SR"] == 70.0
    assert "cap-multi" not in saved  # nothing evaluated there


def test_run_refuses_a_trial_count_below_one(exps: ModuleType, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        exps.main(["run", "reference", "--trials", "0"])
    assert exc.value.code == 2
    assert "--trials must be at least 1, got 0" in capsys.readouterr().err


def test_the_report_keeps_what_it_cannot_recompute(exps: ModuleType, tmp_path: Path) -> None:
    """Recordings and checkpoints are not committed: a report on a machine without them takes
    the VDF values from the committed per-frame cache, else the previous report's statistics
    (marked), and leaves a box plot alone that would lose methods."""
    import numpy as np

    exp = exps.EXPERIMENTS["grasp-multi"]
    vista, dp3 = exp.trains[0], exp.trains[1]
    assert (vista.label, dp3.label) == ("vista", "dp3")
    for tr in (vista, dp3):
        d = tmp_path / exp.key / exps.eval_name(tr, exp.tests[0])
        d.mkdir(parents=True)
        ckpt = exps.checkpoint_dir(tmp_path, exp, tr, exps.Recipe())
        summary = {"all": {"n": 10, "SR": 50.0}}
        res = {"summary": summary, "complete": True, "episodes": 10, "policy": f"{tr.variant} ({ckpt.name})"}
        (d / "results.json").write_text(json.dumps(res))
    cache = tmp_path / exp.key / "vdf_contact"
    cache.mkdir()
    np.save(cache / "vista.npy", np.array([1.0, 2.0, 3.0, 4.0, 5.0], dtype=np.float32))
    png = tmp_path / exp.key / "vdf_dispersion.png"
    png.write_bytes(b"an earlier plot")
    old = {"median_mm": 9.5, "iqr_mm": 1.25, "std_mm": 0.5, "frames": 77}
    sim = {"vista_deformation_across_objects": {"variants": ["a", "b"], "cosine": [[1.0, 0.25], [0.25, 1.0]]}}
    previous = {exp.key: {"vdf_contact": {"vista": old, "dp3": old}}, "feature_similarity": sim}
    (tmp_path / "summary.json").write_text(json.dumps(previous))

    text = exps.report(tmp_path, tmp_path / "no-data", exps.Recipe()).read_text()
    assert "| vista | 5 | 3.00 | 2.00 | 1.41 |" in text  # from the cache, not the old statistics
    assert "| dp3 (previous report) | 77 | 9.50 | 1.25 | 0.50 |" in text
    assert png.read_bytes() == b"an earlier plot"  # redrawing it would drop dp3
    assert "Box plot: vista, dp3." in text
    assert "| a | 1.00 | 0.25 |" in text and "from the previous report" in text
    saved = json.loads((tmp_path / "summary.json").read_text())
    assert saved[exp.key]["vdf_contact"]["dp3"]["from_previous_report"] is True
    assert saved[exp.key]["vdf_contact"]["vista"]["frames"] == 5

    (cache / "dp3.npy").write_bytes((cache / "vista.npy").read_bytes())
    text = exps.report(tmp_path, tmp_path / "no-data", exps.Recipe()).read_text()
    assert "previous report)" not in text.split("## Feature")[0]
    assert png.read_bytes() != b"an earlier plot"  # every method has values now: redrawn


def test_a_recording_stopped_short_is_not_taken_for_a_dataset(exps: ModuleType, tmp_path: Path) -> None:
    import numpy as np

    from vista_rt.recording import DatasetWriter

    data = tmp_path / "data"
    killed = DatasetWriter(data / "cap-2cm")  # a session stopped before the first episode was written
    killed.close()
    assert (data / "cap-2cm" / "meta").is_dir()
    assert exps.recorded_episodes(data / "cap-2cm") == 0
    short = DatasetWriter(data / "cap-6cm")
    for _ in range(3):
        short.add_episode(action=np.zeros((4, 2)))
    short.close()
    assert exps.recorded_episodes(data / "cap-6cm") == 3
    assert exps.recorded_episodes(data / "absent") == 0
    exp = exps.EXPERIMENTS["cap-boundary"]
    tr = next(t for t in exp.trains if t.dataset == "cap-6cm")
    with pytest.raises(SystemExit, match=r"cap-6cm has 3 complete episodes, 20 are needed"):
        exps.train(exp, tr, tmp_path / "results", data, exps.Recipe(steps=10, lr=3e-4))


def test_an_evaluation_is_redone_when_its_checkpoint_was_trained_again(exps: ModuleType, tmp_path: Path) -> None:
    ckpt = tmp_path / "checkpoints" / "grasping-grasping-multi-vista-d20-s6000-lr0.0003"
    res = tmp_path / "reference" / "vista--seen" / "results.json"
    res.parent.mkdir(parents=True)
    done = {"complete": True, "episodes": 40, "policy": f"vista ({ckpt.name})"}
    res.write_text(json.dumps(done))
    assert exps.evaluation_is_current(res, ckpt, 40)  # no checkpoint on disk: the name decides
    assert not exps.evaluation_is_current(res, ckpt, 41)  # too few episodes
    assert not exps.evaluation_is_current(res, ckpt.with_name("other"), 40)  # another checkpoint
    ckpt.mkdir(parents=True)
    weights = ckpt / "grasping-vista.safetensors"
    weights.write_bytes(b"w")
    os.utime(weights, (1000.0, 1000.0))
    os.utime(res, (2000.0, 2000.0))
    assert exps.evaluation_is_current(res, ckpt, 40)  # evaluated after the training
    os.utime(weights, (3000.0, 3000.0))
    assert not exps.evaluation_is_current(res, ckpt, 40)  # the checkpoint was trained again since
    res.write_text(json.dumps({**done, "complete": False}))
    os.utime(res, (4000.0, 4000.0))
    assert not exps.evaluation_is_current(res, ckpt, 40)  # an interrupted evaluation
    res.write_text("{not json")
    assert not exps.evaluation_is_current(res, ckpt, 40)
    assert not exps.evaluation_is_current(tmp_path / "absent.json", ckpt, 40)


def test_the_report_names_the_model_size_of_each_checkpoint(exps: ModuleType) -> None:
    def recipe(ckpt: str) -> str:
        return str(exps._recipe_of({"policy": f"vista ({ckpt})"}))

    assert recipe("grasping-grasping-multi-vista-d20-s6000-lr0.0003") == "6000 @ 3e-04"
    assert recipe("grasping-grasping-multi-vista-mid-d20-s6000-lr0.0003") == "6000 @ 3e-04, mid size"
    assert recipe("grasping-grasping-multi-vista-simple-dp3-d20-s6000-lr0.0003") == "6000 @ 3e-04, simple-dp3 size"
    assert recipe("grasping-grasping-multi-dp3-wrist-d20-s2000") == "2000 @ 1e-04"


def test_evaluation_only_overrides_reach_vista_rt_eval(
    exps: ModuleType, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls: list[list[str]] = []
    monkeypatch.setattr(exps, "_run", lambda cmd, log: calls.append([str(c) for c in cmd]))
    exp = exps.EXPERIMENTS["reference"]
    tr = exps.Train("x", "vista", "grasping-multi", preset="simple-dp3", inference=("policy.inference_steps=3",))
    ckpt = tmp_path / "ckpt"
    exps.evaluate(exp, tr, exp.tests[0], ckpt, tmp_path, 40)
    (cmd,) = calls
    assert cmd[cmd.index("eval") - 2 : cmd.index("eval")] == ["--set", "policy.inference_steps=3"]
    assert f"policy.checkpoint={ckpt}" in cmd and cmd[cmd.index("--name") + 1] == "x--seen"
    # a row without overrides sets nothing more
    exps.evaluate(exp, exps.Train("y", "vista", "grasping-multi"), exp.tests[0], ckpt, tmp_path, 40)
    assert "policy.inference_steps=3" not in calls[1]
