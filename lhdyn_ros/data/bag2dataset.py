"""``lhdyn bag2dataset``: bags (ROS 2 sqlite3/mcap, ROS 1) and the paper's CSV logs -> one dataset.

Every input is read (:mod:`.bagio` / :mod:`.importers`), resampled onto one grid and split at gaps
(:mod:`.resample`), and written with :func:`~lhdyn_ros.data.flight.write_dataset`. Splits: ``--split auto``
takes each flight's split from an ``lhdyn simulate`` manifest.json beside the bag (whole recordings stay in
one split), else chooses them by :mod:`.splits` (whole recordings ~70/15/15, time blocks of one or two
recordings, ``--valid`` / ``--test`` patterns). Any unusable input stops the run with one line naming
file, topic and reason (exit code 2) before anything is written; repairs (implausible samples against
:class:`~lhdyn_ros.data.limits.Limits` among them) are counted and printed in the summary. The dataset
appears whole or not at all (:func:`~lhdyn_ros.data.flight.write_dataset`); an existing one is replaced
only with ``--overwrite``.
"""
from __future__ import annotations

import dataclasses
import json
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from .. import options
from ..errors import DataError, UsageError
from ..options import option
from ..state import MOTOR_UNITS, RATE_HZ, TWIST_FRAMES
from . import bagio, importers, resample, splits, ulog
from .flight import SPLITS, check_output, write_dataset
from .limits import LIMITS, Limits
from .motors import MotorInput, fit_thrust_curve


@dataclass
class SourceOptions:
    """Options of the PX4 sources (ULog files) and of motor commands."""

    motor_source: str = option("auto", "ULog motor topic (auto: esc_status rpm, else actuator_motors, else "
                                       "actuator_outputs)", choices=ulog.MOTOR_SOURCES)
    min_log_rate: float | None = option(None, "refuse a ULog topic logged slower than this, Hz",
                                        metavar="HZ", default_text="half of --rate")
    pwm_min: float | None = option(None, "PWM of command 0 (--motor-units pwm_us), µs", metavar="US",
                                   default_text=f"a ULog's PX4 PWM minimum of its motor outputs, else "
                                                f"{MotorInput.pwm_min:g}")
    pwm_max: float | None = option(None, "PWM of command 1 (--motor-units pwm_us), µs", metavar="US",
                                   default_text=f"a ULog's PX4 PWM maximum of its motor outputs, else "
                                                f"{MotorInput.pwm_max:g}")

    def pwm_range(self) -> tuple[float, float]:
        """(pwm_min, pwm_max) µs: the options given, :class:`MotorInput`'s defaults for the others."""
        return (MotorInput.pwm_min if self.pwm_min is None else float(self.pwm_min),
                MotorInput.pwm_max if self.pwm_max is None else float(self.pwm_max))

    @property
    def pwm_given(self) -> bool:
        return self.pwm_min is not None or self.pwm_max is not None

    @classmethod
    def add_arguments(cls, parser):
        options.add_arguments(parser.add_argument_group("PX4 logs and motor commands"), cls)


def add_arguments(parser):
    parser.add_argument("inputs", nargs="+", metavar="BAG",
                        help="ROS 2 bag directories, ROS 1 .bag files, PX4 .ulg logs, NeuroBEM/PI-TCN .csv "
                             "files, or an `lhdyn simulate` output directory (all its bags, with their splits)")
    parser.add_argument("-o", "--out", required=True, help="dataset directory to write")
    parser.add_argument("--odom-topic", default=None, help="nav_msgs/msg/Odometry topic (default: found by type)")
    parser.add_argument("--motor-topic", default=None,
                        help="Float32MultiArray or JointState motor topic (default: found by type)")
    parser.add_argument("--twist-frame", choices=TWIST_FRAMES, default=TWIST_FRAMES[0],
                        help="frame of the odometry twist (default %(default)s: body = child frame, REP 105)")
    parser.add_argument("--motor-units", choices=MOTOR_UNITS, default=MOTOR_UNITS[0],
                        help="motor speed units or command kind: rad_s, rpm; normalized (0..1), "
                             "normalized_signed (-1..1), pwm_us (see --pwm-min/--pwm-max) (default %(default)s; "
                             "a ULog says its own)")
    parser.add_argument("--rate", type=float, default=RATE_HZ, help="output grid rate in Hz (default %(default)g)")
    parser.add_argument("--split", choices=("auto",) + SPLITS, default="auto",
                        help="split of every flight (default auto: from a simulate manifest, else whole "
                             "recordings ~70/15/15, or time blocks of fewer than 3 recordings; see --valid/--test)")
    parser.add_argument("--max-gap", type=float, default=None,
                        help="split recordings at gaps longer than this many s "
                             "(default 5 x median spacing, within 0.05..0.2 s)")
    parser.add_argument("--min-seconds", type=float, default=1.0, help="drop pieces shorter than this (default 1)")
    parser.add_argument("--csv-format", choices=("auto", "neurobem", "pitcn"), default="auto")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing dataset at -o whole (default: refuse)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar and no summary")
    splits.SplitOptions.add_arguments(parser)
    SourceOptions.add_arguments(parser)
    Limits.add_arguments(parser)


def _sim_manifest(directory: Path) -> dict | None:
    path = directory / "manifest.json"
    if not path.is_file():
        return None
    try:
        m = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return m if str(m.get("format", "")).startswith("lhdyn-sim/") else None


def expand_inputs(inputs):
    """``[(path, split_from_manifest_or_None, entry_or_None)]`` with simulate output directories expanded."""
    out = []
    for raw in inputs:
        path = Path(raw)
        if path.is_dir() and not (path / "metadata.yaml").exists():
            m = _sim_manifest(path)
            if m is None:
                raise DataError("directory is neither a ROS 2 bag (no metadata.yaml) nor an lhdyn simulate "
                                "output (no manifest.json)", path, hint="pass bag directories or .bag/.csv files")
            out.extend((path / e["bag"], e.get("split"), e) for e in m["flights"])
            continue
        m = _sim_manifest(path.parent)
        entry = None
        if m is not None:
            entry = next((e for e in m["flights"] if e.get("bag") == path.name), None)
        out.append((path, entry.get("split") if entry else None, entry))
    return out


def convert(inputs, out, odom_topic=None, motor_topic=None, twist_frame=TWIST_FRAMES[0],
            motor_units=MOTOR_UNITS[0], rate_hz=RATE_HZ, split="auto", max_gap=None, min_seconds=1.0,
            csv_format="auto", progress=True, limits: Limits = LIMITS, overwrite=False,
            split_options: splits.SplitOptions | None = None, source_options: SourceOptions | None = None):
    """Convert ``inputs`` into a dataset at ``out``; returns ``(flights, repairs_by_source)``."""
    from tqdm import tqdm

    split_options = split_options or splits.SplitOptions()
    src_opts = source_options or SourceOptions()
    requested = MotorInput(motor_units, *src_opts.pwm_range())  # checks units and the PWM range
    min_log_rate = src_opts.min_log_rate if src_opts.min_log_rate is not None else 0.5 * rate_hz
    if split != "auto" and (split_options.valid is not None or split_options.test is not None):
        raise UsageError(f"--split {split} puts every flight in one split; --valid/--test choose them",
                         "--split", hint="drop --split, or drop --valid/--test")
    if not rate_hz > 0:
        raise UsageError(f"rate must be > 0 Hz, not {rate_hz}", "--rate")
    limits.check()
    check_output(out, overwrite, inputs)  # before the (long) reading, again when writing
    items = expand_inputs(inputs)
    bar = tqdm(total=len(items), unit="bag", desc="bag2dataset", disable=not progress, file=sys.stderr,
               postfix={"msgs": "0"})
    msgs = [0]

    def tick(n):
        msgs[0] += n
        bar.set_postfix(msgs=str(msgs[0]), refresh=False)
        bar.refresh()

    flights, repairs_by_source, sources, fixed, units_seen, pwm_seen = [], {}, [], set(), [], []
    try:
        for path, sim_split, entry in items:
            bar.set_description(f"bag2dataset {path.name}")
            if path.suffix.lower() == ".csv":
                streams = importers.read_csv(path, csv_format, motor_units=motor_units)  # CSV velocities: world
            elif path.suffix.lower() == ".ulg":
                streams = ulog.read_ulog(path, src_opts.motor_source, requested, min_log_rate,
                                         pwm_from_log=not src_opts.pwm_given)
            else:
                streams = bagio.read_streams(path, odom_topic, motor_topic, twist_frame, motor_units, progress=tick,
                                             pwm_range=src_opts.pwm_range())
            if units_seen and streams.motor_units != units_seen[0][1]:
                raise DataError(f"motors in {streams.motor_units}, but {units_seen[0][0]} holds "
                                f"{units_seen[0][1]}: one dataset has one kind of motor input", path,
                                streams.motor_topic, hint="convert them into separate datasets")
            units_seen.append((path, streams.motor_units))
            if streams.pwm_range is not None:
                if pwm_seen and tuple(streams.pwm_range) != pwm_seen[0][1]:
                    raise DataError(f"PWM range {streams.pwm_range[0]:g}-{streams.pwm_range[1]:g} µs "
                                    f"({streams.pwm_from}), but {pwm_seen[0][0]} has {pwm_seen[0][1][0]:g}-"
                                    f"{pwm_seen[0][1][1]:g} µs: one dataset has one command range", path,
                                    streams.motor_topic, hint="convert them into separate datasets, or give "
                                    "--pwm-min/--pwm-max")
                pwm_seen.append((path, tuple(streams.pwm_range)))
            this_split = split if split != "auto" else (sim_split or "train")
            name = path.name[:-len(path.suffix)] if path.suffix else path.name
            meta = {"storage": streams.storage, "odom_type": streams.odom_type, "motor_type": streams.motor_type,
                    "recording": name}
            if split != "auto" or sim_split:
                meta["split_from"] = "option" if split != "auto" else "manifest"
            if entry:
                meta.update({k: entry[k] for k in ("family", "speed", "seed") if k in entry})
            fl, rep = resample.to_flights(streams, rate_hz=rate_hz, name=name, split=this_split, max_gap=max_gap,
                                          min_seconds=min_seconds, meta=meta, limits=limits)
            flights.extend(fl)
            if "split_from" in meta:
                fixed.update(f.name for f in fl)
            repairs_by_source[str(path)] = dict(rep)
            sources.append({"path": str(path), "storage": streams.storage, "odom_topic": streams.odom_topic,
                            "motor_topic": streams.motor_topic, "frame_id": streams.frame_id,
                            "child_frame_id": streams.child_frame_id, "split": this_split, "flights": len(fl),
                            **({"pwm_range_us": list(streams.pwm_range), "pwm_from": streams.pwm_from}
                               if streams.pwm_range is not None else {})})
            bar.update(1)
    except BaseException:
        bar.leave = False  # clear the bar so the error stands alone on its line
        bar.close()
        raise
    bar.close()
    units = units_seen[0][1] if units_seen else motor_units
    motor_input = MotorInput(units, *(pwm_seen[0][1] if pwm_seen else src_opts.pwm_range()))
    if motor_input.is_command:  # commands: the thrust curve fitted on these flights, applied to every row
        curve, r2 = fit_thrust_curve(flights, 1.0 / rate_hz)
        motor_input = dataclasses.replace(motor_input, curve=curve)
        for f in flights:
            f.data[:, 1 + 13:] = motor_input.curved(f.data[:, 1 + 13:])
        fit_record = {"thrust_curve_r2": r2}
    else:
        fit_record = {}
    flights, split_record = splits.assign(flights, split_options, frozenset(fixed)) if split == "auto" else \
        (flights, {"rule": f"--split {split}"})
    for src in sources:
        names = {f.name for f in flights if f.meta.get("source") == src["path"]}
        src["split"] = "/".join(s for s in SPLITS if any(f.split == s for f in flights if f.name in names)) \
            or src["split"]
    extra = {"sources": sources, "repairs": repairs_by_source,
             "topics": sorted({s["odom_topic"] for s in sources} | {s["motor_topic"] for s in sources}),
             "motors": {**motor_input.to_dict(), **fit_record},
             "conversion": {"twist_frame": twist_frame, "motor_units": units,
                            "interpolation": "linear (p, v, w, u), slerp (q)", "max_gap_s": max_gap,
                            "min_seconds": min_seconds, "limits": dataclasses.asdict(limits)},
             "splits": split_record}
    write_dataset(out, flights, rate_hz, extra, overwrite=overwrite, inputs=[p for p, _, _ in items] + list(inputs))
    return flights, repairs_by_source


def summary_lines(flights, repairs_by_source, split_record=None):
    lines = [f"{'flight':<36} {'split':<6} {'duration':>9} {'samples':>8} {'mean v':>7} {'max v':>7}"]
    for f in flights:
        s = f.summary()
        lines.append(f"{f.name:<36} {f.split:<6} {s['duration_s']:>8.1f}s {s['samples']:>8d} "
                     f"{s['mean_speed']:>6.2f}  {s['max_speed']:>6.2f}")
    total = Counter()
    for rep in repairs_by_source.values():
        total.update(rep)
    if split_record:
        counts = ", ".join(f"{s} {sum(f.split == s for f in flights)}" for s in SPLITS)
        lines.append(f"splits ({split_record['rule']}): {counts}" +
                     (f"; {split_record['note']}" if split_record.get("note") else ""))
    if total:
        lines.append("repairs: " + "; ".join(f"{k}: {v}" for k, v in sorted(total.items())))
    else:
        lines.append("repairs: none")
    return lines


def run(args) -> int:
    flights, reps = convert(args.inputs, args.out, args.odom_topic, args.motor_topic, args.twist_frame,
                            args.motor_units, args.rate, args.split, args.max_gap, args.min_seconds,
                            args.csv_format, progress=not args.quiet, limits=Limits.from_args(args),
                            overwrite=args.overwrite, split_options=splits.SplitOptions.from_args(args),
                            source_options=options.from_args(SourceOptions, args))
    if not args.quiet:
        record = json.loads((Path(args.out) / "dataset.json").read_text()).get("splits")
        for line in summary_lines(flights, reps, record):
            print(line)
        print(f"wrote {len(flights)} flights -> {Path(args.out) / 'dataset.json'}")
    return 0
