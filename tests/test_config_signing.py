"""Signing settings: the key from hex, a file (permissions checked) or a passphrase; gcs_system_ids."""

from __future__ import annotations

import hashlib
import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from companion.config import load_config, signing_key
from companion.errors import ConfigError
from tests.conftest import ROOT
from tests.test_config import MINIMAL

KEY = bytes(range(32))


def _write(tmp_path: Path, link_yaml: str) -> Path:
    p = tmp_path / "cfg.yaml"
    p.write_text(yaml.safe_dump(MINIMAL) + "link:\n" + link_yaml)
    return p


def test_unquoted_all_digit_key_names_the_key(tmp_path: Path) -> None:
    digits = "1234567890" * 6 + "1234"
    with pytest.raises(ConfigError, match=r"link\.signing_key_hex: must be a quoted string") as info:
        load_config(_write(tmp_path, f"  signing_key_hex: {digits}\n"))
    assert str(tmp_path) in str(info.value)
    cfg = load_config(_write(tmp_path, f"  signing_key_hex: '{digits}'\n"))
    assert signing_key(cfg.link) == bytes.fromhex(digits)


def test_cli_reports_unquoted_key_in_one_line(tmp_path: Path) -> None:
    path = _write(tmp_path, "  signing_key_hex: " + "7" * 64 + "\n")
    result = subprocess.run([sys.executable, "-m", "companion.cli", "run", "--config", str(path), "--duration", "1"],
                            capture_output=True, text=True, timeout=60, cwd=ROOT, check=False)
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr and "signing_key_hex" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("content", [KEY, KEY.hex().encode() + b"\n"])
def test_key_file_private_is_read(tmp_path: Path, content: bytes) -> None:
    key_file = tmp_path / "key"
    key_file.write_bytes(content)
    key_file.chmod(0o600)
    cfg = load_config(_write(tmp_path, f"  signing_key_file: {key_file}\n"))
    assert signing_key(cfg.link) == KEY


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o620, 0o666])
def test_key_file_readable_by_others_is_refused(tmp_path: Path, mode: int) -> None:
    key_file = tmp_path / "key"
    key_file.write_bytes(KEY)
    key_file.chmod(mode)
    with pytest.raises(ConfigError, match=r"link\.signing_key_file: .*group or others"):
        load_config(_write(tmp_path, f"  signing_key_file: {key_file}\n"))


def test_key_file_missing_or_bad(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"link\.signing_key_file: .*not found"):
        load_config(_write(tmp_path, f"  signing_key_file: {tmp_path / 'nope'}\n"))
    bad = tmp_path / "bad"
    bad.write_bytes(b"short")
    bad.chmod(0o600)
    with pytest.raises(ConfigError, match="64 hexadecimal characters or 32 raw bytes"):
        load_config(_write(tmp_path, f"  signing_key_file: {bad}\n"))


def test_passphrase_hashed_as_mavproxy_does(tmp_path: Path) -> None:
    cfg = load_config(_write(tmp_path, "  signing_passphrase: 'correct horse'\n"))
    key = signing_key(cfg.link)
    assert key == hashlib.sha256(b"correct horse").digest()
    if importlib.util.find_spec("MAVProxy") is not None:
        from MAVProxy.modules.mavproxy_signing import SigningModule

        # The method uses no instance state: call it unbound, as MAVProxy's "signing setup" does.
        assert SigningModule.passphrase_to_key(None, "correct horse") == key  # type: ignore[arg-type]


def test_only_one_key_source(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="give only one of"):
        load_config(_write(tmp_path, f"  signing_key_hex: '{KEY.hex()}'\n  signing_passphrase: x\n"))


def test_gcs_system_ids(tmp_path: Path) -> None:
    assert load_config(_write(tmp_path, "  system_id: 1\n")).link.gcs_system_ids == (255,)
    assert load_config(_write(tmp_path, "  gcs_system_ids: [255, 250]\n")).link.gcs_system_ids == (255, 250)
    assert load_config(_write(tmp_path, "  gcs_system_ids: []\n")).link.gcs_system_ids == ()
    with pytest.raises(ConfigError, match=r"link\.gcs_system_ids\[1\]: must be in \[1, 255\]"):
        load_config(_write(tmp_path, "  gcs_system_ids: [255, 0]\n"))
