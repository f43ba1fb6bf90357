"""``oluc calib labels --mocap M --uwb U --site S --out F [--time-offset auto|SECONDS] [--nlos 0|1|geometry]``"""

from __future__ import annotations

import argparse
import logging
import math
import os
import re
from pathlib import Path

import numpy as np

from app.argtools import add_json_option, examples
from app.commands._common import print_json
from app.commands.calib_site import register_site
from calib.errors import InputError, OutputError
from calib.io.atomic import check_output_file
from calib.io.clockfile import read_clock
from calib.io.mocap import MocapTake, is_motive_csv, read_mocap
from calib.io.site import read_site, write_site
from calib.io.uwbcsv import read_measurements, write_uwb_csv
from calib.labelling.labels import LabelOptions, LabelReport, label_measurements, site_with_survey
from calib.records.pose import POSE_COLUMNS

log = logging.getLogger(__name__)


def _offset(text: str) -> float | None:
    if text == "auto":
        return None
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is neither 'auto' nor a number of seconds") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError("the offset must be a finite number of seconds")
    return value


def _nlos(text: str) -> int | str:
    if text in ("0", "1"):
        return int(text)
    if text == "geometry":
        return text
    raise argparse.ArgumentTypeError(f"'{text}' is not 0, 1 or geometry")


def _body(text: str) -> tuple[str, str]:
    uwb_id, sep, body = text.partition("=")
    if not sep or not uwb_id or not body:
        raise argparse.ArgumentTypeError(f"'{text}' is not ID=BODY")
    return uwb_id, body


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a number") from None
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError("must be a positive number of seconds")
    return value


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calib", help="training labels from motion capture")
    csub = p.add_subparsers(dest="calib_command", metavar="SUBCOMMAND", required=True)
    lab = csub.add_parser(
        "labels", help="label UWB ranges with the mocap antenna-to-antenna distance",
        epilog=examples("oluc calib labels --mocap run/mocap.csv --uwb run/uwb.log --site run/site.toml --out run/labels.uwb.csv"),
        description=(
            "Aligns the mocap and UWB host clocks (t_host = t_mocap + offset + drift_ppm*1e-6*(t_mocap - t0)), "
            "interpolates the tag's rigid body at each range (linear position, slerp orientation, no extrapolation), "
            "adds the antenna lever arms of the site's [lever_arms_m] and writes true_range_m, nlos and group."
        ),
    )
    lab.add_argument("--mocap", required=True, metavar="M",
                     help="Motive CSV export, <body>.pose.csv, a mocap/ folder of them, or a run directory")
    lab.add_argument("--uwb", required=True, metavar="U", help="UWB CSV, recording (.log) or run directory")
    lab.add_argument("--site", required=True, metavar="S", help="site.toml (anchors, lever arms, obstacles)")
    lab.add_argument("--out", required=True, metavar="F", help="labelled UWB CSV to write")
    lab.add_argument("--time-offset", type=_offset, default=None, metavar="auto|SECONDS",
                     help="host-minus-mocap clock offset in seconds (no drift); 'auto' (default) estimates offset "
                          "and drift from the ranges")
    lab.add_argument("--clock", metavar="FILE",
                     help="a known clock instead of --time-offset: TOML with offset_s, drift_ppm, t0_s "
                          "(the run directory's clock.toml layout)")
    lab.add_argument("--latency", type=float, default=0.0, metavar="S",
                     help="serial/USB delay between a range's measurement and its host stamp, s (default 0); each "
                          "range is labelled at its measurement instant, and the reported offset is net of it")
    lab.add_argument("--nlos", type=_nlos, default=0, metavar="0|1|geometry",
                     help="how each range's class is set. 0 (default): every range LoS, for a session with a clear "
                          "line of sight throughout (lab-los). 1: every range NLoS, for a session blocked "
                          "throughout. geometry: NLoS where the segment from tag to anchor crosses one of the site's "
                          "[obstacles], else LoS, for a session with obstacles in the room: lab-nlos sessions are "
                          "labelled with --nlos geometry (a session labelled 1 throughout teaches LaNANN that its "
                          "clear ranges are NLoS too)")
    lab.add_argument("--session", help="session name for group (<session>/<anchor>); default: the run directory "
                                       "as <parent>/<name>, or the UWB file's name")
    lab.add_argument("--max-gap", type=_positive, default=0.05, metavar="S",
                     help="drop ranges inside mocap gaps longer than S seconds (default 0.05)")
    lab.add_argument("--body", type=_body, action="append", default=[], metavar="ID=BODY",
                     help="bind a UWB tag or anchor id to a mocap rigid body (repeatable)")
    lab.add_argument("--up-axis", choices=("y", "z"), default=None,
                     help="up axis of a Motive export (default: the site's [mocap] up_axis, else Motive's Y-up)")
    lab.add_argument("--site-out", metavar="PATH",
                     help="where to write the site with the anchors surveyed from mocap "
                          "(default: F's name with .site.toml; give S to update it in place)")
    add_json_option(lab)
    lab.set_defaults(func=run)
    register_site(csub)


def _session_name(uwb_path: Path) -> str:
    """A run directory is named with its parent too: importers write OUT/<experiment>/<robot>/, and robot names
    repeat across experiments, which would merge different sessions' links into one group."""
    run = None
    if uwb_path.is_dir():
        run = uwb_path.resolve()
    elif uwb_path.name in ("uwb.csv", "uwb.log"):
        run = uwb_path.resolve().parent
    if run is not None:
        return f"{run.parent.name}/{run.name}" if run.parent.name else run.name
    name = uwb_path.name
    for suffix in (".uwb.csv", ".uwb.log", ".csv", ".log"):
        if name.endswith(suffix):
            return name[: -len(suffix)]
    return name


def _default_site_out(out: Path) -> Path:
    name = out.name
    for suffix in (".uwb.csv", ".csv"):
        if name.endswith(suffix):
            name = name[: -len(suffix)]
            break
    return out.with_name(name + ".site.toml")


def _summary(report: LabelReport, out: Path, site_out: Path | None) -> dict:
    c = report.clock
    a = report.alignment
    return {
        "out": str(out),
        "site_out": None if site_out is None else str(site_out),
        "n_in": report.n_in,
        "n_labelled": report.n_labelled,
        "n_outside_mocap": report.n_outside_mocap,
        "n_in_gap": report.n_in_gap,
        "max_gap_s": report.max_gap_s,
        "time_offset": "auto" if a is not None else "given",
        "latency_s": report.latency_s,
        "offset_s": c.offset_s,
        "offset_sigma_s": c.offset_sigma_s,
        "drift_ppm": c.drift_ppm,
        "drift_sigma_ppm": c.drift_sigma_ppm,
        "t0_s": c.t0_s,
        "inlier_fraction": None if a is None else a.inlier_fraction,
        "agreement_fraction": report.agreement_fraction,
        "residual_rms_m": None if a is None else a.residual_rms_m,
        "link_bias_m": None if a is None else dict(a.link_bias_m),
        "tags": {t: {"body": ant.body, "lever_arm_m": [float(x) for x in ant.lever_arm_m]}
                 for t, ant in report.rig.tags.items()},
        "anchors_site": {k: [float(x) for x in v] for k, v in report.rig.anchors_site.items()},
        "anchors_surveyed": sorted(report.rig.survey),
    }


def _fmt_sigma(v: float | None, scale: float, unit: str) -> str:
    return "" if v is None else f" +- {v * scale:.2f} {unit}"


def _up_axis(args: argparse.Namespace, site_extra: dict) -> str | None:
    if args.up_axis is not None:
        return args.up_axis
    table = site_extra.get("mocap", {})
    up = table.get("up_axis") if isinstance(table, dict) else None
    if up is None:
        return None
    if not isinstance(up, str) or up.lower() not in ("y", "z"):
        raise InputError(f"{up!r} must be \"Y\" or \"Z\"", path=args.site, column="mocap.up_axis")
    return up.lower()


def _file_kind(path: Path) -> str | None:
    """"mocap" or "uwb" from a file's first line (None: a folder, unreadable, or neither)."""
    if not path.is_file():
        return None
    if is_motive_csv(path):
        return "mocap"
    try:
        with open(path, "rb") as fh:
            head = fh.readline(4096).lstrip(b"\xef\xbb\xbf").rstrip(b"\r\n").decode("utf-8", "replace")
    except OSError:
        return None
    fields = {f.strip() for f in head.split(",")}
    if set(POSE_COLUMNS) <= fields:
        return "mocap"
    if "range_m" in fields or _RECORDING_LINE.match(head):
        return "uwb"
    return None


_RECORDING_LINE = re.compile(r"^\d+(\.\d+)? \S")  # "<host time s> <line as received>"


def check_not_swapped(mocap: Path, uwb: Path) -> None:
    """--mocap and --uwb each given the other's kind of file is said in those words, before a reader's error about
    a missing column."""
    mocap_kind, uwb_kind = _file_kind(mocap), _file_kind(uwb)
    if mocap_kind == "uwb" and uwb_kind == "mocap":
        raise InputError(f"--mocap and --uwb are swapped: {mocap} holds UWB ranges and {uwb} motion capture; give "
                         f"--mocap {uwb} --uwb {mocap}")
    if uwb_kind == "mocap":
        raise InputError("given as --uwb, but it is a motion-capture file: did you mean --mocap?", path=uwb)
    if mocap_kind == "uwb":
        raise InputError("given as --mocap, but it holds UWB ranges: did you mean --uwb?", path=mocap)


# Below this median height (site frame, metres) the bodies are under the floor: the up axis is wrong.
_UNDER_FLOOR_M = -0.1


def _median_height_m(take: MocapTake) -> float:
    z = [b.p_site[:, 2] for b in take.bodies.values() if len(b)]
    return float(np.median(np.concatenate(z))) if z else math.nan


def check_up_axis(args: argparse.Namespace, take: MocapTake, up: str | None) -> None:
    """A take whose bodies lie under the floor was read with the wrong up axis: say which axis puts them above it
    (nothing is written, no site with negative anchor heights)."""
    height_m = _median_height_m(take)
    if not height_m < _UNDER_FLOOR_M:
        return
    axis = up or take.info.get("Up Axis", "y").strip().lower()  # the file's key, else Motive's default
    used = axis if up else f"{axis} (the file's; none given)"
    other = "z" if axis == "y" else "y"
    other_m = _median_height_m(read_mocap(args.mocap, up_axis=other))  # type: ignore[arg-type]
    hint = (f"; with --up-axis {other} it is {other_m:+.2f} m: give --up-axis {other}" if other_m >= _UNDER_FLOOR_M
            else "; check the export's axes")
    raise InputError(f"read with up axis {used}, the bodies' median height is {height_m:+.2f} m, under the "
                     f"floor{hint}", path=args.mocap)


def _refuse_onto_input(site_out: Path, args: argparse.Namespace) -> None:
    """The surveyed site (by default OUT.site.toml, which may well be the --site given) never replaces an input."""
    for given in (args.site, args.mocap, args.uwb, args.clock):
        try:
            same = given is not None and site_out.is_file() and os.path.samefile(site_out, given)
        except OSError:
            same = False
        if same:
            raise OutputError(f"is also an input of this command ({given}); give --site-out another path",
                              path=site_out)


def run(args: argparse.Namespace) -> int:
    uwb_path, out = Path(args.uwb), Path(args.out)
    check_not_swapped(Path(args.mocap), uwb_path)
    if args.clock is not None and args.time_offset is not None:
        raise InputError("give --time-offset or --clock, not both")
    if not math.isfinite(args.latency):
        raise InputError("--latency must be a finite number of seconds")
    site = read_site(args.site)
    clock = read_clock(args.clock) if args.clock else None
    uwb = read_measurements(uwb_path)
    up = _up_axis(args, dict(site.extra))
    take = read_mocap(args.mocap, up_axis=up)  # type: ignore[arg-type]
    check_up_axis(args, take, up)
    bodies = dict(args.body)
    session = args.session or _session_name(uwb_path)
    if out.resolve() == uwb_path.resolve():
        raise InputError("--out would overwrite the UWB input", path=out)
    for target in (out, args.site_out):
        if target is not None:
            check_output_file(target)
    labelled, report = label_measurements(
        uwb, take, site,
        LabelOptions(time_offset_s=args.time_offset, nlos=args.nlos, session=session, max_gap_s=args.max_gap,
                     bodies=bodies, clock=clock, latency_s=args.latency),
    )
    site_out = None
    if report.rig.survey:
        site_out = Path(args.site_out) if args.site_out else _default_site_out(out)
        _refuse_onto_input(site_out, args)
    write_uwb_csv(labelled, out)
    if site_out is not None:
        write_site(site_with_survey(site, report.rig), site_out)
    if args.json:
        print_json(_summary(report, out, site_out))
        return 0
    c = report.clock
    how = "estimated" if report.alignment is not None else "given"
    lat = f" (net of {1e3 * report.latency_s:g} ms latency)" if report.latency_s else ""
    print(f"clock ({how}): offset {c.offset_s:.4f} s{_fmt_sigma(c.offset_sigma_s, 1e3, 'ms')} at mocap "
          f"t0 {c.t0_s:.3f} s{lat}, drift {c.drift_ppm:.2f} ppm{_fmt_sigma(c.drift_sigma_ppm, 1.0, 'ppm')}")
    if report.alignment is not None:
        a = report.alignment
        print(f"agreement: {a.n_inliers}/{a.n_used} ranges ({100 * a.inlier_fraction:.1f} %), "
              f"residual RMS {a.residual_rms_m:.3f} m")
    print(f"labelled {report.n_labelled} of {report.n_in} ranges -> {out}; dropped {report.n_outside_mocap} outside "
          f"the mocap span, {report.n_in_gap} inside mocap gaps > {report.max_gap_s:g} s")
    for a_id, s in report.rig.survey.items():
        p = s.p_site
        print(f"anchor {a_id} (body {s.body}): [{p[0]:.4f}, {p[1]:.4f}, {p[2]:.4f}] m, spread {1e3 * s.spread_m:.1f} mm")
    if site_out is not None:
        print(f"site with surveyed anchors -> {site_out}")
    return 0
