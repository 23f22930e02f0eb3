"""Where no C compiler is found the install goes on without the compiled kernels, and the package
runs their numpy forms: a wheel built with the compiler made to fail, installed outside the tree,
replays a scenario and says the kernels are not built."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

from tests.conftest import ROOT

_SKIP = shutil.ignore_patterns(".venv", ".git", "build", "*.egg-info", "__pycache__", "*.so", ".mypy_cache",
                               ".ruff_cache", ".pytest_cache", ".hypothesis", "wheels", "out")


def test_a_wheel_built_without_a_compiler_runs_on_the_numpy_forms(tmp_path: Path) -> None:
    src = tmp_path / "src"
    shutil.copytree(ROOT, src, ignore=_SKIP)  # no build/ cache: the extension must really compile
    env = {**os.environ, "CC": "/bin/false", "LDSHARED": "/bin/false"}
    wheel_dir = tmp_path / "wheel"
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                            "-w", str(wheel_dir), str(src)], env=env, capture_output=True, text=True, timeout=300)
    assert built.returncode == 0, built.stderr
    wheels = list(wheel_dir.glob("companion-*.whl"))
    assert len(wheels) == 1, wheels
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target", str(site),
                    str(wheels[0])], check=True, timeout=300, capture_output=True)
    assert not list((site / "companion" / "estimator").glob("_kernels*.so")), "the kernels were built after all"
    assert not list((site / "companion" / "timing").glob("_clockfast*.so")), "the clock cores were built after all"
    run_env = {"PYTHONPATH": str(site), "PATH": "/usr/bin:/bin"}
    probe = subprocess.run([sys.executable, "-c", "from companion.estimator import kernels; "
                            "from companion.timing import counter; print(kernels.built(), counter.compiled())"],
                           capture_output=True, text=True, cwd=tmp_path, env=run_env, timeout=60)
    assert probe.stdout.strip() == "False False", probe.stderr
    out = subprocess.run([sys.executable, "-m", "companion.cli", "replay", "--scenario",
                          str(ROOT / "config" / "scenarios" / "aggressive_misaligned.yaml"),
                          "--duration", "20", "--json", "--quiet"], capture_output=True, text=True, cwd=tmp_path,
                         env=run_env, timeout=300)
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary["windows"] > 300 and summary["nis_mean"] < 1.5
