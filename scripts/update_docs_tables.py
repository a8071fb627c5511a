"""Splice generated tables into the docs: every block

    <!-- table: PATH -->
    ...
    <!-- end table -->

in README.md and docs/*.md is replaced by the contents of PATH (relative to the repository root), so the
tables in the docs are always the output of the command that wrote PATH, never typed by hand.

    .venv/bin/python scripts/update_docs_tables.py [--check]
"""
import argparse
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BLOCK = re.compile(r"(<!-- table: (?P<path>\S+) -->\n)(?P<body>.*?)(<!-- end table -->)", re.S)


def splice(text: str) -> str:
    def repl(m):
        src = (ROOT / m.group("path")).read_text()
        return m.group(1) + src.rstrip("\n") + "\n" + m.group(4)
    return BLOCK.sub(repl, text)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="splice generated tables into the docs")
    p.add_argument("--check", action="store_true", help="exit 1 if a doc is out of date, write nothing")
    a = p.parse_args(argv)
    stale = []
    for doc in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        old = doc.read_text()
        new = splice(old)
        if new != old:
            stale.append(doc.relative_to(ROOT))
            if not a.check:
                tmp = doc.with_suffix(".md.tmp")
                tmp.write_text(new)
                tmp.replace(doc)
    verb = "out of date" if a.check else "updated"
    for d in stale:
        print(f"{verb}: {d}")
    return 1 if (a.check and stale) else 0


if __name__ == "__main__":
    sys.exit(main())
