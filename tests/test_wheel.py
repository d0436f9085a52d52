"""The wheel, installed (not editable) into a fresh venv with a read-only site-packages, runs the
quickstart, ``sb3-incrl reproduce simple-maze --runs 2`` and a ``train`` from the packaged YAML,
from another folder: layouts and YAML are package data, and numba's ``cache=True`` falls back to
the user's cache folder when the package folder is not writable.

The fresh venv gets the wheel with ``--no-deps`` and a ``.pth`` naming this interpreter's
site-packages folders (their ``.pth`` files, e.g. the editable install's, are not run from
there), so no dependency is downloaded or installed again. The test runs as root on CI, and
root ignores mode bits: the programs run without CAP_DAC_OVERRIDE (``setpriv``), so
``chmod -R a-w`` really makes the venv read-only for them.
"""

from __future__ import annotations

import os
import pathlib
import shutil
import subprocess
import sys

import pytest

pytest.importorskip("build", reason="the 'dev' extra (build) is not installed")

ROOT = pathlib.Path(__file__).resolve().parent.parent
#: what the copy of the source tree leaves out (a stale build/ would leak into the wheel)
NOT_SOURCE = shutil.ignore_patterns(".git", ".venv", "venv", "build", "dist", "*.egg-info", "__pycache__",
                                    ".pytest_cache", "results", "runs", "logs", "site")
NO_WRITE_OVERRIDE = ["setpriv", "--bounding-set=-dac_override,-dac_read_search,-fowner", "--"]


def run(argv: list[str], **kwargs) -> str:
    result = subprocess.run(argv, capture_output=True, text=True, timeout=600, **kwargs)
    assert result.returncode == 0, f"{argv}\n{result.stdout}\n{result.stderr}"
    return result.stdout


def build_wheel(tmp_path: pathlib.Path) -> pathlib.Path:
    source = tmp_path / "source"
    shutil.copytree(ROOT, source, ignore=NOT_SOURCE)
    run([sys.executable, "-m", "build", "--wheel", "--outdir", str(tmp_path / "dist"), str(source)])
    (wheel,) = (tmp_path / "dist").glob("sb3_incrl-*.whl")
    return wheel


def read_only_venv(tmp_path: pathlib.Path, wheel: pathlib.Path) -> pathlib.Path:
    venv = tmp_path / "venv"
    run([sys.executable, "-m", "venv", "--without-pip", str(venv)])
    python = venv / "bin" / "python"
    run([sys.executable, "-m", "pip", "--python", str(python), "install", "-q", "--no-deps", "--no-index", str(wheel)])
    (site,) = (venv / "lib").glob("python*/site-packages")
    deps = [p for p in sys.path if p.endswith("site-packages") and os.path.isdir(p)]
    (site / "_sb3_incrl_test_deps.pth").write_text("\n".join(deps) + "\n")
    run(["chmod", "-R", "a-w", str(venv)])
    return venv


@pytest.mark.slow
def test_wheel_runs_from_a_read_only_site_packages(tmp_path: pathlib.Path) -> None:
    prefix = []
    if os.geteuid() == 0:
        if shutil.which("setpriv") is None:
            pytest.fail("running as root: setpriv (util-linux) is needed to drop CAP_DAC_OVERRIDE")
        prefix = NO_WRITE_OVERRIDE
    venv = read_only_venv(tmp_path, build_wheel(tmp_path))
    elsewhere, home, out = tmp_path / "elsewhere", tmp_path / "home", tmp_path / "out"
    for folder in (elsewhere, home, out):
        folder.mkdir()
    env = {"PATH": f"{venv / 'bin'}:/usr/bin:/bin", "HOME": str(home), "MPLBACKEND": "Agg"}
    try:
        def sandboxed(*argv: str) -> str:
            return run([*prefix, *argv], cwd=elsewhere, env=env)

        # the read-only mode is real for the programs below
        probe = sandboxed(str(venv / "bin" / "python"), "-c", "import os, sb3_incrl; d = os.path.dirname(sb3_incrl.__file__); "
                          "print(d); print(os.access(d, os.W_OK))")
        where, writable = probe.split()
        assert pathlib.Path(where).is_relative_to(venv) and writable == "False"

        quickstart = sandboxed(str(venv / "bin" / "python"), str(ROOT / "examples" / "maze_drift.py"))
        assert "greedy path after the drift: 43 steps" in quickstart

        sandboxed("sb3-incrl", "reproduce", "simple-maze", "--runs", "2", "--out", str(out / "simple"), "--no-progress")
        assert {"summary.json", "steps.csv", "simple-maze_epsilon_greedy.png"} <= {p.name for p in (out / "simple").iterdir()}

        sandboxed("sb3-incrl", "train", "--env", "sb3_incrl/SimpleMaze-v0", "-n", "2000", "--eval-freq", "0",
                  "--seed", "0", "-f", str(out / "logs"), "--verbose", "0")  # the packaged zoo_configs YAML
        assert (out / "logs" / "tabular_q" / "sb3_incrl-SimpleMaze-v0_1" / "sb3_incrl-SimpleMaze-v0.zip").is_file()
        # numba's cache went to the user's folder, since the package folder is read-only
        assert list((home / ".cache" / "numba").rglob("*.nbi"))
    finally:
        subprocess.run(["chmod", "-R", "u+w", str(venv)], check=True)  # so that pytest can delete tmp_path
