"""``vista-rt train``: bad inputs are one line and exit 2 with nothing written; a run writes a checkpoint."""

from __future__ import annotations

import io
import logging
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import structlog

from tests.learning.synth import write_dataset
from vista_rt import cli
from vista_rt.console import Console
from vista_rt.learning import train_cli


@dataclass
class Result:
    code: int
    out: str
    err: str


def vrt(*argv: str) -> Result:
    out, err = io.StringIO(), io.StringIO()
    code = cli.main(list(argv), Console(out, err))
    return Result(code, out.getvalue(), err.getvalue())


@pytest.fixture(autouse=True)
def _cwd_and_logging(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    monkeypatch.chdir(tmp_path)
    saved = structlog.get_config()
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    structlog.configure(**saved)
    root.handlers[:] = handlers
    root.setLevel(level)


@pytest.fixture(scope="module")
def datasets(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("cli")
    return {
        "grasping": write_dataset(base / "grasping", lengths=(8, 9, 10)),
        "no-wrist": write_dataset(base / "no-wrist", lengths=(8, 9), wrist=False),
        "cap": write_dataset(base / "cap", lengths=(8, 9), task="cap-unscrewing"),
    }


def error_line(r: Result) -> str:
    lines = [ln for ln in r.err.splitlines() if ln.startswith("vista-rt: error:")]
    assert len(lines) == 1, r.err
    assert "Traceback" not in r.err
    return lines[0]


@pytest.mark.parametrize(
    ("key", "extra", "message"),
    [
        ("missing", [], "does not exist"),
        ("cap", [], "holds cap-unscrewing demonstrations, not grasping"),
        ("no-wrist", ["--variant", "dp3-wrist"], "variant dp3-wrist needs data/wrist_point_cloud"),
        ("grasping", ["--variant", "tdf-dm"], "variant tdf-dm needs data/tactile"),
        ("grasping", ["--demos", "4"], "--demos 4: dataset .* has 3 episodes"),
        ("grasping", ["--resume"], "--resume: no checkpoint with training state"),
        ("grasping", ["--variant", "vista-xl"], "invalid choice: 'vista-xl'"),
        ("grasping", ["--demos", "0"], "expected an integer >= 1"),
    ],
)
def test_bad_inputs_are_one_line_exit_2_and_write_nothing(
    datasets: dict[str, Path], tmp_path: Path, key: str, extra: list[str], message: str
) -> None:
    ds = datasets.get(key, tmp_path / "missing")
    out = tmp_path / "ckpt"
    r = vrt("train", "--task", "grasping", "--dataset", str(ds), "--out", str(out), "--no-progress", *extra)
    assert r.code == 2
    assert re.search(message, error_line(r)), error_line(r)
    assert not out.exists()
    assert not (tmp_path / "runs").exists()


def test_a_short_run_writes_a_checkpoint_and_refuses_to_overwrite_it(datasets: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "ckpt"
    argv = ["train", "--task", "grasping", "--dataset", str(datasets["grasping"]), "--out", str(out),
            "--steps", "1", "--batch-size", "2", "--val-ratio", "0", "--no-progress", "--seed", "3",
            "--threads", "1"]  # fmt: skip
    r = vrt(*argv)
    assert r.code == 0, r.err
    assert "trained grasping/vista to step 1" in r.out
    assert sorted(p.name for p in out.iterdir()) == [
        "grasping-vista.json", "grasping-vista.safetensors", "grasping-vista.train.safetensors",
    ]  # fmt: skip
    before = (out / "grasping-vista.json").read_bytes()
    r = vrt(*argv)
    assert r.code == 2 and "exists (pass --resume to continue it or --overwrite" in error_line(r)
    assert (out / "grasping-vista.json").read_bytes() == before
    r = vrt(*argv, "--steps", "2", "--seed", "4", "--resume")
    assert r.code == 2 and "its seed 3 differs from 4" in error_line(r)
    r = vrt(*argv, "--steps", "2", "--resume")
    assert r.code == 0, r.err
    assert "to step 2" in r.out


def test_presets_listed_without_torch_match_the_model() -> None:
    from vista_rt.policy.model import PRESETS

    assert tuple(PRESETS) == train_cli.PRESETS
    assert train_cli.TASKS == cli.TASKS
