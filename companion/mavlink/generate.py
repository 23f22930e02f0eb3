"""Generate the Python module of our MAVLink dialect with pymavlink's mavgen.

mavgen resolves ``<include>`` relative to the including file's directory, so the dialect XML is
copied into a temporary directory together with the chain of standard definitions it includes
(common.xml → standard.xml → minimal.xml, taken from the installed pymavlink).  The generated
header names the XML files by basename only, so the output depends only on the XML and on the
pymavlink version: a pymavlink upgrade makes the committed module stale (regenerate it).
"""

from __future__ import annotations

import contextlib
import filecmp
import io
import shutil
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import pymavlink
from pymavlink.generator import mavgen, mavparse

from companion.errors import CompanionError

PACKAGE_DIR = Path(__file__).resolve().parent
DIALECT_XML = PACKAGE_DIR / "companion.xml"
DIALECT_MODULE = PACKAGE_DIR / "dialect" / "companion.py"


class DialectError(CompanionError):
    """The dialect XML is invalid or mavgen failed."""


def definitions_dir() -> Path:
    """The directory of pymavlink's message definitions that holds common.xml."""
    root = Path(pymavlink.__file__).resolve().parent
    # Wheels ship the XML next to the pre-generated modules; a source checkout keeps it in
    # message_definitions/v1.0 (the directory name is historical, it serves MAVLink 2 too).
    for candidate in (root / "dialects" / "v20", root.parent / "message_definitions" / "v1.0"):
        if (candidate / "common.xml").is_file():
            return candidate
    raise DialectError(f"common.xml not found in the pymavlink installation at {root}")


def _includes(xml_path: Path) -> list[str]:
    try:
        tree = ET.parse(xml_path)
    except (OSError, ET.ParseError) as exc:
        raise DialectError(f"{xml_path}: cannot parse ({exc})") from None
    return [(el.text or "").strip() for el in tree.getroot().findall("include")]


def _stage(xml_path: Path, workdir: Path) -> Path:
    """Copy the dialect and every file it includes (recursively) into workdir."""
    staged = workdir / xml_path.name
    shutil.copyfile(xml_path, staged)
    defs = definitions_dir()
    pending = _includes(xml_path)
    seen: set[str] = set()
    while pending:
        name = pending.pop()
        if name in seen:
            continue
        seen.add(name)
        source = defs / name
        if not source.is_file():
            raise DialectError(f"{xml_path}: included {name} not found in {defs}")
        shutil.copyfile(source, workdir / name)
        pending.extend(_includes(source))
    return staged


def generate(output: Path = DIALECT_MODULE, xml_path: Path = DIALECT_XML) -> Path:
    """Run mavgen (Python, wire protocol 2.0) on ``xml_path`` and write the module to ``output``.

    The module's ``DIALECT`` is the stem of ``output``; the file is replaced only on success.
    """
    output = Path(output)
    with tempfile.TemporaryDirectory(prefix="companion-mavgen-") as tmp:
        work = Path(tmp)
        staged = _stage(Path(xml_path), work)
        target = work / output.name
        opts = mavgen.Opts(str(target), wire_protocol=mavparse.PROTOCOL_2_0, language="Python",
                           validate=True)
        log = io.StringIO()
        try:
            # mavgen chats on stdout and calls sys.exit() on schema violations.
            with contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
                ok = mavgen.mavgen(opts, [str(staged)])
        except SystemExit as exc:
            raise DialectError(f"mavgen rejected {xml_path}: {exc.code}") from None
        except mavparse.MAVParseError as exc:
            raise DialectError(f"mavgen cannot parse {xml_path}: {exc}") from None
        if not ok or not target.is_file():
            last = log.getvalue().strip().splitlines()[-1:] or ["no output"]
            raise DialectError(f"mavgen failed on {xml_path}: {last[0]}")
        output.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(target, output)
    return output


def is_stale(committed: Path = DIALECT_MODULE, xml_path: Path = DIALECT_XML) -> bool:
    """True when regenerating ``xml_path`` would change the committed module (or it is missing)."""
    committed = Path(committed)
    if not committed.is_file():
        return True
    with tempfile.TemporaryDirectory(prefix="companion-check-") as tmp:
        fresh = generate(Path(tmp) / committed.name, xml_path)
        return not filecmp.cmp(fresh, committed, shallow=False)
