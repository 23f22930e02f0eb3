"""The Dockerfile is linted here (no Docker engine needed) and its install step is exercised."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import dockerfile
import yaml

from tests.conftest import ROOT


def commands() -> list[dockerfile.Command]:
    return list(dockerfile.parse_file(str(ROOT / "Dockerfile")))


def test_dockerfile_lint() -> None:
    cmds = commands()
    names = [c.cmd for c in cmds]
    base = cmds[names.index("FROM")].value[0]
    assert re.fullmatch(r"python:\d+\.\d+\.\d+-slim-\w+", base), "pin the base image to a release"
    for c in cmds:
        if c.cmd == "RUN" and "pip install" in c.original:
            assert "--no-cache-dir" in c.original
        assert c.cmd != "ADD", "COPY, not ADD"
    # runs as a non-root user, after everything is installed
    assert names.index("USER") > max(i for i, n in enumerate(names) if n == "RUN")
    assert cmds[names.index("USER")].value[0] not in ("root", "0")
    entry = cmds[names.index("ENTRYPOINT")]
    assert entry.json and entry.value == ("companion",)
    cmd = cmds[names.index("CMD")]
    assert cmd.json and cmd.value[:2] == ("run", "--config")
    # the config it runs exists and the exposed port is the one that config listens on
    cfg_path = cmd.value[2]
    assert cfg_path.startswith("/etc/companion/")
    local = ROOT / "config" / Path(cfg_path).relative_to("/etc/companion")
    url = yaml.safe_load(local.read_text())["link"]["url"]
    port = url.rsplit(":", 1)[1]
    assert f"{port}/udp" in [c.value[0] for c in cmds if c.cmd == "EXPOSE"]
    # every path it copies exists
    for c in cmds:
        if c.cmd == "COPY":
            for src in c.value[:-1]:
                assert (ROOT / src).exists(), src


def test_install_step_gives_a_working_command(tmp_path: Path) -> None:
    """What `pip install .` in the image produces: a wheel whose `companion` runs outside the tree."""
    wheel_dir = tmp_path / "wheel"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
                    "-w", str(wheel_dir), str(ROOT)], check=True, timeout=300, capture_output=True)
    wheels = list(wheel_dir.glob("companion-*.whl"))
    assert len(wheels) == 1
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target", str(site),
                    str(wheels[0])], check=True, timeout=300, capture_output=True)
    assert (site / "companion" / "mavlink" / "companion.xml").exists()
    assert (site / "companion" / "mavlink" / "dialect" / "companion.py").exists()
    env = {"PYTHONPATH": str(site), "PATH": "/usr/bin:/bin"}
    out = subprocess.run([sys.executable, "-m", "companion.cli", "check", "--config",
                          str(ROOT / "config" / "default.yaml"), "--json"], capture_output=True, text=True,
                         cwd=tmp_path, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    assert '"ok": true' in out.stdout
    # and it is the installed copy that ran, not the source tree
    where = subprocess.run([sys.executable, "-c", "import companion; print(companion.__file__)"],
                           capture_output=True, text=True, cwd=tmp_path, env=env, timeout=60)
    assert where.stdout.startswith(str(site))
