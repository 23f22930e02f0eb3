#!/usr/bin/env python3
"""Regenerate companion/mavlink/dialect/companion.py from companion/mavlink/companion.xml.

    python tools/gen_dialect.py          # rewrite the committed module
    python tools/gen_dialect.py --check  # exit 1 if the committed module is stale
"""

from __future__ import annotations

import argparse
import sys

from companion.errors import CompanionError
from companion.mavlink.generate import DIALECT_MODULE, DIALECT_XML, generate, is_stale


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--check", action="store_true",
                        help="do not write; exit 1 when the committed module differs from mavgen's output")
    args = parser.parse_args(argv)
    try:
        if args.check:
            if is_stale(DIALECT_MODULE, DIALECT_XML):
                print(f"{DIALECT_MODULE} is stale: run python tools/gen_dialect.py", file=sys.stderr)
                return 1
            print(f"{DIALECT_MODULE} is up to date")
            return 0
        generate(DIALECT_MODULE, DIALECT_XML)
    except CompanionError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {DIALECT_MODULE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
