"""Write docs/reference/cli.md from the argparse parser of ``warp-organs`` (its help texts).

    python docs/gen_cli.py           # rewrite the page
    python docs/gen_cli.py --check   # exit 1 when the page is out of date (a test runs this)
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

PAGE = Path(__file__).resolve().parent / "reference" / "cli.md"


def render() -> str:
    from warp_organs.cli import build_parser

    os.environ["COLUMNS"] = "100"  # argparse wraps help to the terminal width: fix it
    p = build_parser()
    p.prog = "warp-organs"
    out = ["# Command line", "", "Generated from the parser by `python docs/gen_cli.py`; every subcommand's",
           "`--help`, verbatim.", "", "```text", p.format_help().rstrip(), "```", ""]
    sub = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
    for name, sp in sub.choices.items():
        sp.prog = f"warp-organs {name}"
        out += [f"## {name}", "", "```text", sp.format_help().rstrip(), "```", ""]
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true")
    args = ap.parse_args(argv)
    text = render()
    if args.check:
        if not PAGE.is_file() or PAGE.read_text() != text:
            print(f"{PAGE} is out of date: run python docs/gen_cli.py", file=sys.stderr)
            return 1
        return 0
    PAGE.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
