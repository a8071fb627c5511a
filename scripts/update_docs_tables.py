"""Splice generated tables into the docs: every block

    <!-- table: PATH -->
    ...
    <!-- end table -->

in README.md and docs/*.md is replaced by the contents of PATH (relative to the repository root), so the
tables in the docs are always the output of the command that wrote PATH, never typed by hand.
``PATH#TEXT`` takes only the first markdown table of PATH whose header line contains TEXT.

    .venv/bin/python scripts/update_docs_tables.py [--check]
"""
import argparse
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BLOCK = re.compile(r"(<!-- table: (?P<path>[^\n]+?) -->\n)(?P<body>.*?)(<!-- end table -->)", re.S)


def source(ref: str) -> str:
    """The text ``ref`` (``PATH`` or ``PATH#TEXT``, see the module doc) stands for."""
    path, _, header = ref.partition("#")
    text = (ROOT / path).read_text()
    if not header:
        return text
    lines = text.splitlines()
    for i, line in enumerate(lines):
        if line.startswith("|") and header in line:
            end = i
            while end < len(lines) and lines[end].startswith("|"):
                end += 1
            return "\n".join(lines[i:end]) + "\n"
    raise SystemExit(f"update_docs_tables: no table with {header!r} in its header in {path}")


def splice(text: str) -> str:
    def repl(m):
        return m.group(1) + source(m.group("path")).rstrip("\n") + "\n" + m.group(4)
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
