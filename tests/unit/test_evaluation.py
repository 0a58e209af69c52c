"""``vista-rt eval``: aggregation with a task's metrics, JSON + Markdown results, bad input."""

from __future__ import annotations

import argparse
import io
import json
import math
import os
from pathlib import Path
from typing import Any

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco (the tasks do)

from vista_rt.config import Config
from vista_rt.console import Console
from vista_rt.evaluation import (
    EpisodeRow,
    EvalReport,
    add_eval_parser,
    aggregate,
    cmd_eval,
    eval_config_updates,
    format_table,
    results_table,
    summarize,
    write_report,
)
from vista_rt.runtime.service import EpisodeResult
from vista_rt.safety.watchdog import Level
from vista_rt.tasks.base import MetricSpec, get_task
from vista_rt.tasks.disturbances import with_updates

SPECS = (MetricSpec("success", "SR"), MetricSpec("fall_off", "FR"), MetricSpec("lift_m", "lift", "mean"))


def row(i: int, variant: str, success: bool, reason: str, **metrics: float) -> EpisodeRow:
    return EpisodeRow(
        index=i,
        seed=100 + i,
        variant=variant,
        success=success,
        reason=reason,
        metrics={"success": float(success), **metrics},
        safety="OK",
        sim_time_s=8.0,
        wall_time_s=2.0,
    )


ROWS = [
    row(0, "box-4cm", True, "placed", fall_off=0.0, lift_m=0.08),
    row(1, "box-4cm", False, "dropped during transport", fall_off=1.0, lift_m=0.05),
    row(2, "box-2cm", True, "placed", fall_off=0.0, lift_m=0.09),
    row(3, "box-2cm", False, "closed to 4.0 cm and lifted empty | no contact", lift_m=math.nan),
]


# ----------------------------------------------------------------------------- aggregation


def test_aggregate_rates_means_and_missing_values() -> None:
    agg = aggregate(SPECS, ROWS)
    assert agg["SR"] == pytest.approx(50.0)
    assert agg["FR"] == pytest.approx(100.0 / 3)  # the 4th episode has no fall-off value: not counted
    assert agg["lift"] == pytest.approx((0.08 + 0.05 + 0.09) / 3)  # NaN left out
    assert math.isnan(aggregate(SPECS, [])["SR"])
    assert aggregate((MetricSpec("lift_m", "med", "median"),), ROWS)["med"] == pytest.approx(0.08)
    with pytest.raises(ValueError, match="unknown aggregation 'sum'"):
        aggregate((MetricSpec("lift_m", "x", "sum"),), ROWS)


def test_an_invalid_episode_counts_as_a_failure_and_stays_out_of_the_means() -> None:
    broken = EpisodeRow(
        index=4,
        seed=104,
        variant="box-2cm",
        success=False,
        reason="invalid: simulation diverged at t=3.100 s: bad qvel at DOF 7 (joint 'obj'); MuJoCo reset the state",
        metrics={"success": 0.0, "fall_off": 0.0, "lift_m": 2.4e5},
        safety="PROTECTIVE_STOP",
        sim_time_s=8.0,
        wall_time_s=2.0,
        info={"sim_diverged": "3.100"},
    )
    assert broken.invalid and not ROWS[0].invalid
    assert broken.outcome == "invalid (simulation diverged)"
    agg = aggregate(SPECS, [*ROWS, broken])
    assert agg["SR"] == pytest.approx(40.0)  # 2 of 5
    assert agg["FR"] == pytest.approx(25.0)  # a rate: 1 of 4 with a value
    assert agg["lift"] == pytest.approx((0.08 + 0.05 + 0.09) / 3)  # the blow-up's 240 km left out
    s = summarize(SPECS, [*ROWS, broken])
    assert s.invalid == 1 and s.to_json()["all"]["invalid"] == 1
    assert "1 of 5 episodes invalid: the simulation diverged" in format_table(s)
    assert summarize(SPECS, ROWS).invalid == 0


def test_summary_per_variant_in_the_task_order() -> None:
    s = summarize(SPECS, ROWS, ["box-2cm", "box-4cm"])
    assert list(s.per_variant) == ["box-2cm", "box-4cm"]
    assert s.counts == {"box-2cm": 2, "box-4cm": 2}
    assert s.per_variant["box-4cm"]["SR"] == pytest.approx(50.0)
    assert s.per_variant["box-4cm"]["FR"] == pytest.approx(50.0)
    table = format_table(s)
    lines = table.splitlines()
    assert lines[0].split() == ["variant", "n", "SR", "FR", "lift"]
    assert [ln.split()[0] for ln in lines[2:]] == ["box-2cm", "box-4cm", "all"]
    assert "50.0%" in lines[-1]
    js = s.to_json()
    assert js["all"]["n"] == 4 and js["per_variant"]["box-2cm"]["FR"] == 0.0


def result(i: int, success: bool, reason: str, level: Level = Level.OK, **metrics: float) -> EpisodeResult:
    return EpisodeResult(
        index=i,
        seed=i,
        success=success,
        reason=reason,
        sim_time_s=8.0,
        wall_time_s=2.0,
        level=level,
        events=[],
        metrics={"success": float(success), **metrics},
        ticks=160,
        late_actions=0,
        info={"variant": "box-4cm"},
    )


def test_results_table_for_vista_rt_run_uses_the_task_metrics() -> None:
    task = get_task("grasping")
    text = results_table(task, [result(0, True, "ok"), result(1, False, "tripped", Level.STOP)])
    header = text.splitlines()[0].split()
    assert header[:3] == ["variant", "n", task.metrics[0].label]
    all_row = next(ln for ln in text.splitlines() if ln.startswith("all"))
    assert "50.0%" in all_row
    assert "1 of 2 episodes ended in a safety stop" in text


def test_report_files_hold_every_episode_and_its_reason(tmp_path: Path) -> None:
    report = EvalReport(
        name="t",
        task="grasping",
        policy="expert",
        objects=["seen"],
        variants=["box-2cm", "box-4cm"],
        disturbance="drops:0.2",
        seed=100,
        rows=ROWS,
        summary=summarize(SPECS, ROWS, ["box-2cm", "box-4cm"]),
        wall_s=12.0,
        created_at="2026-01-01T00:00:00Z",
    )
    js, md = write_report(report, tmp_path / "out")
    data = json.loads(js.read_text())  # strict JSON: NaN became null
    assert data["format"] == "vista-rt/eval" and data["episodes"] == 4 and data["complete"] is True
    assert [e["reason"] for e in data["episode_results"]] == [r.reason for r in ROWS]
    assert data["episode_results"][3]["metrics"]["lift_m"] is None
    assert data["summary"]["all"]["SR"] == pytest.approx(50.0)
    assert [m["label"] for m in data["metrics"]] == ["SR", "FR", "lift"]
    text = md.read_text()
    assert "| variant | n | SR | FR | lift |" in text
    assert "| 1 | 101 | box-4cm | failure | dropped during transport | no | yes | 0.05 |" in text
    assert "lifted empty \\| no contact" in text  # a | inside a reason does not break the table
    assert not list((tmp_path / "out").glob(".*"))  # no temporary files left


# ----------------------------------------------------------------------------- end to end


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="vista-rt")
    sub = parser.add_subparsers(dest="command")
    add_eval_parser(sub)
    return parser.parse_args(["eval", *argv])


def run_cli(argv: list[str], base: dict[str, Any] | None = None) -> tuple[int, str, str]:
    """What ``vista-rt eval ARGV`` does once the lead wires it: load the config with the
    command's updates, then cmd_eval."""
    args = parse([*argv, "--no-progress"])
    cfg = with_updates(Config.model_validate(base or {}), eval_config_updates(args))
    out, err = io.StringIO(), io.StringIO()
    code = cmd_eval(args, cfg, Console(out=out, err=err))
    return code, out.getvalue(), err.getvalue()


@pytest.mark.slow
def test_eval_runs_seeded_episodes_and_writes_results(tmp_path: Path) -> None:
    args = ["--task", "grasping", "--policy", "expert", "--episodes", "2", "--seed", "5"]
    code, out, err = run_cli([*args, "--out", str(tmp_path), "--name", "g"])
    assert code == 0, err
    data = json.loads((tmp_path / "g" / "results.json").read_text())
    assert data["task"] == "grasping" and data["policy"] == "expert" and data["seed"] == 5
    eps = data["episode_results"]
    assert [e["seed"] for e in eps] == [5, 6]  # episode i uses seed S + i
    assert all(e["reason"] and e["outcome"].startswith(("success", "failure")) for e in eps)
    task = get_task("grasping")
    assert [m["key"] for m in data["metrics"]] == [m.key for m in task.metrics]
    assert all(set(e["metrics"]) >= {m.key for m in task.metrics[:1]} for e in eps)
    assert data["config"]["recorder"]["enabled"] is False
    md = (tmp_path / "g" / "results.md").read_text()
    for e in eps:
        assert e["reason"].split("|")[0].strip() in md
    assert task.metrics[0].label in out.splitlines()[1].split()  # the printed table's header
    assert "results: " in out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--objects", "no-such-object"], "has no variant 'no-such-object'"),
        (["--disturbance", "wobble"], "has no disturbance 'wobble'"),
        (["--disturbance", "occlusion:2"], "occlusion fraction must be in (0, 1)"),
    ],
)
def test_bad_input_is_one_line_exit_2_and_writes_nothing(tmp_path: Path, argv: list[str], message: str) -> None:
    code, _, err = run_cli(["--episodes", "1", "--out", str(tmp_path / "res"), *argv])
    assert code == 2
    assert message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "res").exists()


def test_unwritable_out_is_refused_before_running(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    code, _, err = run_cli(["--episodes", "1", "--out", str(blocker)])
    assert code == 2 and "not a directory" in err.lower()
    assert blocker.read_text() == "not a directory"


@pytest.mark.slow
def test_unknown_policy_is_exit_2(tmp_path: Path) -> None:
    code, _, err = run_cli(["--episodes", "1", "--policy", "no-such-policy", "--out", str(tmp_path)])
    assert code == 2 and "no-such-policy" in err and len(err.strip().splitlines()) == 1
    assert not list(tmp_path.iterdir())  # no results, not even an empty directory


@pytest.mark.slow
def test_frame_filter_disturbances_run_through_the_runtime_hook(tmp_path: Path) -> None:
    code, _, err = run_cli(["--episodes", "1", "--disturbance", "occlusion", "--out", str(tmp_path), "--name", "o"])
    assert code == 0, err
    assert json.loads((tmp_path / "o" / "results.json").read_text())["disturbance"] == "occlusion"


def test_episodes_zero_is_a_usage_error() -> None:
    with pytest.raises(SystemExit) as exc:
        parse(["--episodes", "0"])
    assert exc.value.code == 2
