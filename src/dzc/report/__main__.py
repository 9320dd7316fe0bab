"""``python -m dzc.report DIR``: write DIR/report.html from DIR/result.json."""

from __future__ import annotations

import sys

from . import report_from_dir


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1 or argv[0] in ("-h", "--help"):
        print("usage: python -m dzc.report DIR   (DIR holds result.json from `dzc solve --out DIR`)", file=sys.stderr)
        return 2
    print(report_from_dir(argv[0]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
