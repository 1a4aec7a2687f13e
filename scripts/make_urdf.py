#!/usr/bin/env python3
"""Regenerate ``core/data/arm.urdf`` from an arm description (default ``core/data/arm.json``).

Usage (from the repository root)::

    python scripts/make_urdf.py                 # rewrite core/data/arm.urdf
    python scripts/make_urdf.py --check         # exit 1 if the URDF is out of date
    python scripts/make_urdf.py -i my_arm.json -o my_arm.urdf
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from core.kinematics import ArmGeometry, to_urdf  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-i", "--input", type=Path, default=ROOT / "core/data/arm.json")
    parser.add_argument("-o", "--output", type=Path, default=ROOT / "core/data/arm.urdf")
    parser.add_argument("--check", action="store_true", help="only compare, do not write")
    args = parser.parse_args(argv)
    text = to_urdf(ArmGeometry.load(args.input))
    if args.check:
        current = args.output.read_text(encoding="utf-8") if args.output.exists() else ""
        if current != text:
            print(f"{args.output} is out of date: run scripts/make_urdf.py", file=sys.stderr)
            return 1
        print(f"{args.output} is up to date")
        return 0
    args.output.write_text(text, encoding="utf-8")
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
