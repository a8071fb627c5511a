"""Measurement logs: the line that heads a benchmark's rows in ``docs/results/*.md``, and their atomic append.

A run's rows sit under one line naming the command that made them (without ``--markdown FILE``), the machine
(processor, cores) and its load average when the rows were written, so a figure is never read without the
conditions it was measured in.
"""
from __future__ import annotations

import os
import platform
import shlex
import sys
from pathlib import Path

from .. import files


def command(argv: list | None = None) -> str:
    """The benchmark's command line (script name and arguments) without ``--markdown FILE``."""
    argv = sys.argv if argv is None else argv
    out = [Path(argv[0]).name]
    skip = False
    for a in argv[1:]:
        if skip:
            skip = False
        elif a == "--markdown":
            skip = True
        elif not a.startswith("--markdown="):
            out.append(shlex.quote(a))
    return " ".join(out)


def header(extra: str = "", argv: list | None = None) -> str:
    """```command```: machine, cores, load average now (+ ``extra``): the line above a run's rows."""
    machine = platform.processor() or platform.machine()
    return (f"`{command(argv)}`: {machine}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at the "
            f"end{', ' + extra if extra else ''}")


def append(path, lines: list) -> Path:
    """Append ``lines`` (one blank line before them) to the Markdown file ``path``, atomically: the file is
    whole before and after (:func:`lhdyn_ros.files.write_text`)."""
    path = Path(path)
    old = path.read_text(encoding="utf-8") if path.is_file() else ""
    if old and not old.endswith("\n"):
        old += "\n"
    return files.write_text(path, old + ("\n" if old else "") + "\n".join(lines) + "\n")


def publish(text: str, markdown=None) -> None:
    """A benchmark's report: printed, and written (atomically) to ``markdown`` if given."""
    print(text)
    if markdown:
        files.write_text(markdown, text)
