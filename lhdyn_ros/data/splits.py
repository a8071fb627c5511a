"""Train / valid / test splits of a dataset's flights, chosen without hand edits.

A *recording* is one input file (a bag, a ULog, a CSV log); the pieces it was cut into at gaps are its
flights and share its name (``Flight.meta["recording"]``). The rule, deterministic for the same inputs:

- **three or more recordings**: whole recordings go to one split each, about 70 / 15 / 15 by count, with at
  least one in ``valid`` and one in ``test``. Recordings are ordered by name and the valid / test ones are
  taken evenly spaced through that order (alternating), so with chronological names they spread over
  the sessions instead of all being the last ones;
- **one or two recordings**: each recording long enough (:func:`min_cut_seconds`, 8.7 s) is cut in time
  into three blocks, the first 70 % of its duration ``train``, then 15 % ``valid``, then 15 % ``test``,
  with ``gap`` seconds (default 1 s, more than a model's history plus its 60-step horizon at 100 Hz) left
  out between blocks so that no window of one split overlaps another's. Blocks are flights named
  ``NAME-train`` / ``NAME-valid`` / ``NAME-test`` (``meta["block"]``); a shorter recording stays whole in
  ``train`` (said in the record's ``note``);
- ``--valid PATTERN`` / ``--test PATTERN`` choose recordings explicitly: a substring of the recording's
  or flight's name, or a shell-style glob when it holds ``*``, ``?`` or ``[``. Every flight matched goes
  there (a flight matching both is an error), every other flight to ``train``. A pattern that matches
  nothing is a one-line :class:`~lhdyn_ros.errors.UsageError` listing the names.

Flights whose split is already fixed (an ``lhdyn simulate`` manifest, or a block cut earlier) keep it in
the automatic rule. :func:`assign` does the choosing; :func:`run` is ``lhdyn split DATASET``, which changes a
dataset's splits in place (atomically, through :func:`~lhdyn_ros.data.flight.write_dataset`: the manifest's
content hashes and the fingerprint follow) without converting its inputs again.
"""
from __future__ import annotations

import fnmatch
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import options
from ..errors import DataError, UsageError
from ..options import option
from .flight import MANIFEST, SPLITS, Dataset, Flight, write_dataset

#: the automatic rule's shares (train, valid, test), of recordings or of a recording's duration
FRACTIONS = (0.70, 0.15, 0.15)
#: the rule cuts recordings into time blocks when there are fewer recordings than this
MIN_RECORDINGS = 3
#: shortest valid / test block, s (a 20-step history plus a 60-step horizon at 100 Hz is 0.8 s)
MIN_BLOCK_S = 1.0


@dataclass
class SplitOptions:
    """How flights are split (options of ``lhdyn bag2dataset`` and ``lhdyn split``)."""

    valid: str | None = option(None, "recordings for the valid split: a substring of their name, or a glob "
                                     "when it holds *?[ (default: chosen automatically)", metavar="PATTERN")
    test: str | None = option(None, "recordings for the test split, as --valid (default: chosen automatically)",
                              metavar="PATTERN")
    block_gap: float = option(1.0, "seconds left out between the time blocks of a recording cut into "
                                   "train / valid / test (fewer than 3 recordings)", metavar="S", minimum=0.0)

    @classmethod
    def add_arguments(cls, parser):
        options.add_arguments(parser.add_argument_group("splits"), cls)

    @classmethod
    def from_args(cls, args) -> SplitOptions:
        return options.from_args(cls, args)


def recording_of(f: Flight) -> str:
    """The name of the recording a flight was cut from (its own name when unknown)."""
    return str(f.meta.get("recording") or f.name)


def matches(pattern: str, name: str) -> bool:
    """A substring of ``name``, or a shell-style glob (``*?[``) matching it whole."""
    if any(c in pattern for c in "*?["):
        return fnmatch.fnmatchcase(name, pattern)
    return pattern in name


def _explicit(flights: list[Flight], opts: SplitOptions) -> list[Flight]:
    chosen = {}
    for split in ("valid", "test"):
        pattern = getattr(opts, split)
        if pattern is None:
            continue
        hit = [f for f in flights if matches(pattern, recording_of(f)) or matches(pattern, f.name)]
        if not hit:
            names = ", ".join(sorted({recording_of(f) for f in flights}))
            raise UsageError(f"{pattern!r} matches no recording; recordings: {names}", f"--{split}",
                             hint="give a substring of a name, or a glob with * ? [")
        for f in hit:
            if chosen.get(f.name, split) != split:
                raise UsageError(f"flight {f.name} matches both --valid and --test", f"--{split}",
                                 hint="make the patterns disjoint")
            chosen[f.name] = split
    for f in flights:
        f.split = chosen.get(f.name, "train")
    return flights


def _spread(n: int, k: int) -> list[int]:
    """``k`` distinct indices spread evenly over ``range(n)``."""
    return sorted({min(n - 1, int((i + 0.5) * n / k)) for i in range(k)})


def min_cut_seconds(gap: float) -> float:
    """The shortest recording :func:`assign` cuts into time blocks, s."""
    return MIN_BLOCK_S / min(FRACTIONS[1:]) + 2 * gap


def _cut(flights: list[Flight], gap: float) -> list[Flight] | None:
    """One recording's flights (time-ordered pieces) cut into train / valid / test time blocks; ``None``
    when it is too short for blocks of :data:`MIN_BLOCK_S`."""
    durations = [float(f.t[-1] - f.t[0]) if len(f) > 1 else 0.0 for f in flights]
    total = sum(durations)
    usable = total - 2 * gap
    name = recording_of(flights[0])
    if usable * min(FRACTIONS[1:]) < MIN_BLOCK_S:
        return None
    # block edges on the recording's own time axis (the pieces' durations laid end to end)
    ends = np.cumsum([FRACTIONS[0], FRACTIONS[1]]) * usable + np.array([0.0, gap])
    edges = [(0.0, ends[0]), (ends[0] + gap, ends[1]), (ends[1] + gap, total)]
    out = []
    offset = 0.0
    pieces: dict[str, list[np.ndarray]] = OrderedDict((s, []) for s in SPLITS)
    metas: dict[str, dict] = {}
    for f, d in zip(flights, durations):
        local = f.t - f.t[0] + offset
        for split, (a, b) in zip(SPLITS, edges):
            keep = (local >= a - 1e-9) & (local <= b + 1e-9)
            if keep.sum() >= 2:
                pieces[split].append(np.asarray(f.data[keep]))
                metas.setdefault(split, dict(f.meta))
        offset += d
    for split, arrays in pieces.items():
        for k, data in enumerate(arrays):
            meta = {**metas[split], "recording": name, "block": split}
            block = f"{name}-{split}" + (f"_part{k + 1}" if len(arrays) > 1 else "")
            out.append(Flight(name=block, data=data, split=split, meta=meta))
    return out


def assign(flights: list[Flight], opts: SplitOptions | None = None, fixed: frozenset[str] = frozenset()
           ) -> tuple[list[Flight], dict]:
    """Give every flight a split (see the module doc); returns ``(flights, record)`` where ``record`` (for
    the manifest) says which rule chose them. ``fixed``: names of flights whose split is already decided."""
    opts = opts or SplitOptions()
    if opts.valid is not None or opts.test is not None:
        return _explicit(flights, opts), {"rule": "patterns", "valid": opts.valid, "test": opts.test}
    free = [f for f in flights if f.name not in fixed and "block" not in f.meta]
    free_ids = {id(f) for f in free}
    groups: dict[str, list[Flight]] = OrderedDict()
    for f in sorted(free, key=lambda f: (recording_of(f), float(f.t[0]) if len(f) else 0.0, f.name)):
        groups.setdefault(recording_of(f), []).append(f)
    kept = [f for f in flights if id(f) not in free_ids]
    n = len(groups)
    if n == 0:
        return flights, {"rule": "fixed"}
    if n >= MIN_RECORDINGS:
        n_valid = max(1, round(FRACTIONS[1] * n))
        n_test = max(1, round(FRACTIONS[2] * n))
        picks = _spread(n, n_valid + n_test)
        names = list(groups)
        chosen = {names[i]: ("valid", "test")[j % 2] for j, i in enumerate(picks)}
        for rec, fl in groups.items():
            for f in fl:
                f.split = chosen.get(rec, "train")
        return kept + [f for fl in groups.values() for f in fl], {"rule": "whole recordings", "recordings": n}
    cut, short = [], []
    for rec, fl in groups.items():
        blocks = _cut(fl, opts.block_gap)
        if blocks is None:  # too short to hold out anything: all train, said in the record (and the summary)
            short.append(rec)
            for f in fl:
                f.split = "train"
            blocks = fl
        cut.extend(blocks)
    record = {"rule": "time blocks", "recordings": n, "gap_s": opts.block_gap}
    if short:
        record["note"] = (f"{', '.join(short)} shorter than {min_cut_seconds(opts.block_gap):.1f} s: all train; "
                          "choose valid / test flights with `lhdyn split DATASET --valid PATTERN --test PATTERN`")
    return kept + cut, record


# --------------------------------------------------------------------------------------- lhdyn split
def add_arguments(parser):
    parser.add_argument("dataset", metavar="DATASET", help="dataset directory (from lhdyn bag2dataset)")
    parser.add_argument("--auto", action="store_true",
                        help="choose the splits again by the automatic rule (also recordings already assigned)")
    SplitOptions.add_arguments(parser)


def resplit(root, opts: SplitOptions, auto: bool = False) -> tuple[list[Flight], dict]:
    """Change the splits of the dataset at ``root`` (rewritten whole and atomically); returns the flights."""
    ds = Dataset.open(root)
    flights = ds.flights(mmap=True)
    if not flights:
        raise DataError("the dataset has no flights", Path(root) / MANIFEST)
    fixed = frozenset() if auto else frozenset(f.name for f in flights if f.meta.get("split_from") == "manifest")
    flights, record = assign(flights, opts, fixed)
    extra = {k: v for k, v in ds.manifest.items()
             if k not in ("format", "rate_hz", "columns", "frames", "units", "flights")}
    extra["splits"] = record
    for f in flights:  # the file, its size and hash are recomputed when written
        for k in ("file", "bytes", "sha256", "duration_s", "samples", "mean_speed", "max_speed", "split"):
            f.meta.pop(k, None)
    write_dataset(root, flights, ds.rate_hz, extra, overwrite=True)
    return flights, record


def run(args) -> int:
    flights, record = resplit(args.dataset, SplitOptions.from_args(args), auto=args.auto)
    counts = {s: sum(f.split == s for f in flights) for s in SPLITS}
    print(f"{args.dataset}: {record['rule']}: " + ", ".join(f"{s} {counts[s]}" for s in SPLITS))
    for f in flights:
        print(f"  {f.name:<36} {f.split}")
    return 0
