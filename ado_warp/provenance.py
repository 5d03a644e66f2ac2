"""Provenance of a run: the versions of ado-warp and its numeric stack, and the source commit.

Written into the MCAP metadata of ``ado-warp sim`` runs and data-set runs, and into
``summary.json``, so a figure can be traced to the code and library versions that made it.
"""

from __future__ import annotations

import importlib
import platform
import subprocess
from pathlib import Path

UNKNOWN = "unknown"
"""Value of a field that cannot be determined (no git, not a checkout, a module missing)."""

_GIT_TIMEOUT_S = 5.0


def _git(args: list[str], cwd: Path) -> str | None:
    """Stdout of ``git <args>`` run in ``cwd``, stripped; None when git is missing or fails."""
    try:
        done = subprocess.run(
            ["git", *args], cwd=cwd, capture_output=True, text=True, timeout=_GIT_TIMEOUT_S, check=False
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout.strip() if done.returncode == 0 else None


def source_commit(package_dir: str | Path | None = None) -> tuple[str, bool | str]:
    """Git commit and dirty flag of the source checkout the package runs from.

    The package's folder counts as a checkout only when git tracks its ``__init__.py``, so an
    install inside some other repository (a virtual environment in a project folder) is not
    mistaken for the source. Never raises.

    Args:
        package_dir: folder of the package (default: the folder of this module).

    Returns:
        (40-hex commit or "unknown", True when tracked files differ from the commit / False /
        "unknown").
    """
    here = Path(package_dir) if package_dir is not None else Path(__file__).resolve().parent
    if not here.is_dir() or _git(["ls-files", "--error-unmatch", "--", "__init__.py"], here) is None:
        return UNKNOWN, UNKNOWN
    commit = _git(["rev-parse", "HEAD"], here)
    if not commit:
        return UNKNOWN, UNKNOWN
    status = _git(["status", "--porcelain", "--untracked-files=no"], here)
    return commit, (UNKNOWN if status is None else bool(status))


def _module_version(name: str) -> str:
    try:
        return str(importlib.import_module(name).__version__)
    except Exception:  # missing module or no __version__: provenance never fails a run
        return UNKNOWN


def run_provenance() -> dict[str, str | bool]:
    """Versions and source commit of this run.

    Returns:
        ``{"ado_warp": version, "git_commit": 40-hex or "unknown", "git_dirty": bool or "unknown",
        "python": version, "numpy": version, "warp": version, "mujoco": version}`` (a missing
        module reads "unknown").
    """
    from ado_warp import __version__

    commit, dirty = source_commit()
    return {
        "ado_warp": __version__,
        "git_commit": commit,
        "git_dirty": dirty,
        "python": platform.python_version(),
        "numpy": _module_version("numpy"),
        "warp": _module_version("warp"),
        "mujoco": _module_version("mujoco"),
    }


def device_info(device=None) -> dict[str, str]:
    """The Warp device (None: Warp's default), its name and Warp's version, for benchmark and
    sweep records."""
    import warp as wp

    d = wp.get_device(device)
    return {"device": str(d), "device_name": d.name, "warp": wp.config.version}
