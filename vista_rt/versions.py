"""Package versions and the git commit, for the provenance of recordings and datasets."""

from __future__ import annotations

import functools
import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import vista_rt

# distribution names whose versions matter for reproducing a run
TRACKED = (
    "numpy",
    "scipy",
    "torch",
    "mujoco",
    "zarr",
    "numcodecs",
    "pydantic",
    "opencv-python-headless",
    "ur_rtde",
    "pyrealsense2",
    "pyserial",
)


def package_versions() -> dict[str, str]:
    """Installed versions of :data:`TRACKED` (packages that are not installed are left out)."""
    out: dict[str, str] = {}
    for dist in TRACKED:
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            continue
    return out


@functools.lru_cache(maxsize=1)
def git_commit() -> str | None:
    """``HEAD`` of the source checkout vista_rt runs from (``+dirty`` if it has changes), else None."""
    root = Path(vista_rt.__file__).resolve().parent.parent
    if not (root / ".git").exists():
        return None
    try:
        head = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--verify", "-q", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
        )
        if head.returncode != 0 or not head.stdout.strip():
            return None
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    commit = head.stdout.strip()
    return commit + "+dirty" if dirty.stdout.strip() else commit


def provenance() -> dict[str, object]:
    """Everything a recording stores about the software that made it."""
    return {
        "vista_rt": vista_rt.__version__,
        "git_commit": git_commit(),
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "packages": package_versions(),
    }
