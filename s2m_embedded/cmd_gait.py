"""`s2m gait RECORDING [--json] [--plot gait.png]`: a gait report from the insoles alone.

RECORDING: a Moticon OpenGo text export or a session file of `s2m run --record` (its `.partial`
too). Events come from pressure at the device rate, strides from a foot-mounted INS
(firmware_bridge.gait_report). Times are on the recording's own time column.

Without --json: a table of the steps and the summary. --json prints
{"steps": [{"side", "initial_contact_s", "toe_off_s", "stride_length_m", "stride_velocity_m_s"}, ...],
 "walking_distance_m", "mean_speed_m_s", "cadence_strides_per_min"} (null where unknown).
--plot draws the total force with the events and the feet's paths seen from above (matplotlib).
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Optional

from firmware_bridge.gait_report import GaitReport, analyse

from .errors import S2MError
from .insole_gait import load_series


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", help="OpenGo text export or `s2m run --record` session file")
    p.add_argument("--json", action="store_true", help="print the report as JSON on stdout")
    p.add_argument("--plot", metavar="PNG", help="draw force + events and the feet's paths (needs matplotlib)")


def _fmt(x: Optional[float], spec: str) -> str:
    return "-" if x is None else format(x, spec)


def print_table(report: GaitReport, name: str) -> None:
    print(f"{name}: {len(report.steps)} steps, standing load {report.events.standing_load_n:.0f} N")
    print(" side  toe-off s  contact s  swing s  stride s  length m  speed m/s  turn deg")
    for s in report.steps:
        print(f" {s.side:>4}  {s.toe_off_s:9.3f}  {s.initial_contact_s:9.3f}  {s.swing_s:7.3f}  "
              f"{_fmt(s.stride_time_s, '8.3f'):>8}  {_fmt(s.stride_length_m, '8.3f'):>8}  "
              f"{_fmt(s.stride_velocity_m_s, '9.3f'):>9}  {_fmt(s.heading_change_deg, '8.1f'):>8}")
    t = report.timing
    lengths = [s.stride_length_m for s in report.steps if s.stride_length_m is not None and s.stride_time_s]
    mean_len = sum(lengths) / len(lengths) if lengths else None
    print(f"cadence            {_fmt(t['cadence_strides_per_min'], '.1f')} strides/min "
          f"({_fmt(t['cadence_steps_per_min'], '.1f')} steps/min), {int(t['strides'] or 0)} strides")
    print(f"stride / step      {_fmt(t['stride_s'], '.3f')} s / {_fmt(t['step_s'], '.3f')} s")
    print(f"stance / swing     {_fmt(t['stance_fraction'], '.1%')} / {_fmt(t['swing_fraction'], '.1%')} of the "
          f"stride, double support {_fmt(t['double_support_fraction'], '.1%')}")
    print(f"stride length      {_fmt(mean_len, '.3f')} m (mean of full strides)")
    print(f"walking distance   {report.walking_distance_m:.2f} m (left {report.foot_distance_m['L']:.2f}, right "
          f"{report.foot_distance_m['R']:.2f}) in {report.walking_time_s:.2f} s of walking")
    print(f"mean speed         {_fmt(report.mean_speed_m_s, '.3f')} m/s")


def plot(report: GaitReport, path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise S2MError("--plot needs matplotlib: pip install 's2m-embedded[plot]'") from None
    fig, (ax_f, ax_p) = plt.subplots(1, 2, figsize=(13, 4.5), gridspec_kw={"width_ratios": [2, 1]})
    colours = {"L": "tab:blue", "R": "tab:red"}
    for side, foot in report.events.feet.items():
        ax_f.plot(foot.t_s, foot.force, color=colours[side], lw=0.8, label=f"{side} total force")
        ax_f.plot(foot.initial_contact_s, [report.events.standing_load_n * report.events.config.event_frac]
                  * len(foot.initial_contact_s), "v", color=colours[side], ms=5)
        ax_f.plot(foot.toe_off_s, [report.events.standing_load_n * report.events.config.to_frac]
                  * len(foot.toe_off_s), "^", color=colours[side], ms=5, mfc="none")
        track = report.tracks[side]
        ax_p.plot(track.position[:, 0], track.position[:, 2], color=colours[side], lw=1, label=side)
        ax_p.plot(track.position[track.zupt[:, 0], 0], track.position[track.zupt[:, 0], 2], ".",
                  color=colours[side])
    ax_f.set_xlabel("time (s)")
    ax_f.set_ylabel("N")
    ax_f.set_title("force; contacts (filled), toe-offs (open)")
    ax_f.legend(loc="upper right", fontsize=8)
    ax_p.set_xlabel("x (m)")
    ax_p.set_ylabel("z (m)")
    ax_p.set_aspect("equal", adjustable="datalim")
    ax_p.set_title(f"feet from above, {report.walking_distance_m:.2f} m")
    ax_p.legend(fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(path.name + ".partial")
    fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    os.replace(tmp, path)


def run(args: argparse.Namespace) -> int:
    path = Path(args.recording)
    if args.plot is not None and not Path(args.plot).resolve().parent.is_dir():
        raise S2MError(f"--plot {args.plot}: its folder does not exist")
    report = analyse(load_series(path))
    if args.json:
        print(json.dumps(report.to_json(), allow_nan=False))
    else:
        print_table(report, path.name)
    if args.plot is not None:
        plot(report, Path(args.plot))
    return 0
