"""Gait report (firmware_bridge.gait_report) against synthetic truth, on the real walks, and its speed.

    python benchmarks/gait_report.py [--clips 6] [--seconds 40] [--rounds 5] [--shared ../shared]

1. Held-out synthetic clips (plain integer seeds 7001, 7002, ...; the tests use 9001+): walking
   schedules (stand, walk, turn, walk, stop) with the generator's sensor noise, biases,
   quantisation, in-shoe residual pressure and left/right mounting, fed through the real input
   path (raw IMU-frame samples).
   Prints the event errors (median |error|, target <= 20 ms), stride length errors and walking
   distance errors (target <= 3 %) against the clips' own motion (firmware_bridge.gait_truth).
   Random schedules with jogging and side steps are printed apart (no target).
2. The shared real OpenGo walks (no truth): events against the vendor's own step columns, stride
   lengths, cadence, speed and distance, and the consistency checks that make them credible.
3. Speed on a 60 s clip: the whole analysis (events + both INS) against, in the same process and
   alternating rounds, the per-sample orientation filter `imu_frame.to_world_frame` on the same
   data (the runtime's existing device-rate IMU pass), medians; and reading + analysing a 60 s
   session file as `s2m gait` does.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Dict, List

import numpy as np

from firmware_bridge.features import SIDES
from firmware_bridge.foot_ins import foot_ins
from firmware_bridge.gait_report import GaitReport, InsoleSeries, analyse, series_from_recording
from firmware_bridge.gait_truth import compare
from firmware_bridge.imu_frame import to_world_frame
from firmware_bridge.opengo import read_opengo
from firmware_bridge.synthetic import make_clip

EVENT_TARGET_MS = 20.0
LENGTH_TARGET_PCT = 3.0
SPEED_TARGET_S = 0.5


def clip_series(clip) -> Dict[str, InsoleSeries]:
    raw = clip.insole_100_imu_frame.astype(np.float64)
    return {s: InsoleSeries(s, clip.t_100, raw[:, 25 * i:25 * i + 25]) for i, s in enumerate(SIDES)}


def walking_schedule(seconds: float) -> list:
    walk = max(4.0, (seconds - 9.0) / 2)
    return [("stand", 2.0), ("walk", walk), ("turn", 4.0), ("walk", walk), ("stop", 3.0)]


def synthetic(n_clips: int, seconds: float, random_schedule: bool) -> bool:
    title = "random schedules (jog, side steps, ...)" if random_schedule else "walking schedules"
    print(f"\n== synthetic truth: {n_clips} held-out clips, {title}")
    print(" seed  events  IC med  TO med  med|e|  miss extra  strides  len med|e|  len p95|e|  distance m  true m"
          "  error")
    all_ev: List[float] = []
    all_len: List[float] = []
    all_dist: List[float] = []
    for k in range(n_clips):
        seed = (8001 if random_schedule else 7001) + k
        schedule = None if random_schedule else walking_schedule(seconds)
        clip = make_clip(seconds, seed, segments=schedule, residual_pressure=True)
        report = analyse(clip_series(clip))
        e = compare(report, clip.t_100, clip.contact_100, clip.imu_pos_100)
        ev = np.concatenate([e.event_errors_ms["IC"], e.event_errors_ms["TO"]])
        all_ev += list(ev)
        all_len += list(e.stride_errors_pct)
        all_dist.append(e.distance_error_pct)
        lens = np.abs(e.stride_errors_pct)
        print(f" {seed}  {len(ev):6d}  {np.median(e.event_errors_ms['IC']):+6.1f}  "
              f"{np.median(e.event_errors_ms['TO']):+6.1f}  {np.median(np.abs(ev)):6.1f}  {e.missed_events:4d} "
              f"{e.extra_events:5d}  {len(lens):7d}  {np.median(lens):9.2f}%  {np.percentile(lens, 95):9.2f}%  "
              f"{e.distance_m:10.2f}  {e.distance_true_m:6.2f}  {e.distance_error_pct:+5.2f}%")
    ev_med = float(np.median(np.abs(all_ev)))
    len_med = float(np.median(np.abs(all_len)))
    dist_max = float(np.max(np.abs(all_dist)))
    print(f" all: events median |error| {ev_med:.1f} ms (target <= {EVENT_TARGET_MS:.0f}); stride length median "
          f"|error| {len_med:.2f} % (target <= {LENGTH_TARGET_PCT:.0f}); distance |error| max {dist_max:.2f} %, "
          f"mean {np.mean(np.abs(all_dist)):.2f} % (target <= {LENGTH_TARGET_PCT:.0f})")
    return ev_med <= EVENT_TARGET_MS and len_med <= LENGTH_TARGET_PCT and dist_max <= LENGTH_TARGET_PCT


def _vendor_errors(rec, report: GaitReport) -> Dict[str, np.ndarray]:
    out: Dict[str, List[float]] = {"IC": [], "TO": []}
    for side, word, codes in (("L", "left", (11, 15)), ("R", "right", (21, 25))):
        col = rec.extra.get(f"{word} steps[]")
        if col is None:
            continue
        foot = report.events.feet[side]
        for kind, code, ours in (("IC", codes[0], foot.initial_contact_s), ("TO", codes[1], foot.toe_off_s)):
            vendor = rec.t_s[col == code]
            if len(vendor) and len(ours):
                out[kind] += list(1000 * (ours[np.argmin(np.abs(ours[None] - vendor[:, None]), axis=1)] - vendor))
    return {k: np.asarray(v) for k, v in out.items()}


def real(shared: Path) -> None:
    print(f"\n== real OpenGo walks ({shared / 'recordings'}; no truth)")
    reports = {}
    for name in ("normal", "fast"):
        path = shared / "recordings" / f"opengo_walk_{name}.txt"
        if not path.is_file():
            print(f" {path} not found: skipped (set --shared)")
            return
        rec = read_opengo(path, fill="keep", trim=False)
        series = series_from_recording(rec)
        report = analyse(series)
        reports[name] = report
        t = report.timing
        full = [s for s in report.steps if s.stride_length_m is not None and s.stride_time_s is not None]
        lengths = np.array([s.stride_length_m for s in full])
        steady = lengths[1:-1] if len(lengths) > 4 else lengths
        vendor = _vendor_errors(rec, report)
        print(f" {name}: standing load {report.events.standing_load_n:.0f} N; "
              f"{sum(len(f.initial_contact_s) for f in report.events.feet.values())} contacts, "
              f"{sum(len(f.toe_off_s) for f in report.events.feet.values())} toe-offs")
        for side in SIDES:
            foot = report.events.feet[side]
            print(f"   {side} contacts  " + " ".join(f"{x:.2f}" for x in foot.initial_contact_s))
            print(f"   {side} toe-offs  " + " ".join(f"{x:.2f}" for x in foot.toe_off_s))
        print("   stride lengths m (time order): " + " ".join(
            f"{s.side}{s.stride_length_m:.2f}" for s in report.steps if s.stride_length_m is not None))
        for kind in ("IC", "TO"):
            err = vendor[kind]
            if len(err):
                print(f"   vs the vendor's step events, {kind}: {len(err)} events, median {np.median(err):+.1f} ms, "
                      f"median |error| {np.median(np.abs(err)):.1f} ms, max |error| {np.max(np.abs(err)):.1f} ms")
        cadence = t["cadence_strides_per_min"]
        print(f"   cadence {cadence:.1f} strides/min ({t['cadence_steps_per_min']:.1f} steps/min), stride "
              f"{t['stride_s']:.3f} s, stance {t['stance_fraction']:.1%}, double support "
              f"{t['double_support_fraction']:.1%}")
        print(f"   steady strides (first and last full stride left out) {steady.mean():.3f} +- {steady.std():.3f} m; "
              f"walking distance {report.walking_distance_m:.2f} m (L {report.foot_distance_m['L']:.2f}, R "
              f"{report.foot_distance_m['R']:.2f}) in {report.walking_time_s:.2f} s, mean speed "
              f"{report.mean_speed_m_s:.3f} m/s")
        ratio = steady.mean() / 2 / t["cadence_steps_per_min"] * 1000
        print(f"   steady speed = stride length x cadence = {steady.mean() * cadence / 60:.3f} m/s; walk ratio "
              f"(step length / steps per min) {ratio:.2f} mm/(step/min)")
        end = {s: report.tracks[s].position[-1] for s in SIDES}
        print("   end of the path (x sideways, z forward): " + ", ".join(
            f"{s} ({end[s][0]:+.2f}, {end[s][2]:.2f}) m" for s in SIDES))
        spread = []
        for rate in (20.0, 40.0, 80.0):
            for acc in (0.05, 0.1, 0.2):
                spread.append(np.mean([foot_ins(
                    side, report.tracks[side].t_s, series[side].features[:, 16:19], series[side].features[:, 19:22],
                    report.events.feet[side].start_s, report.events.feet[side].end_s, still_acc_g=acc,
                    still_rate_dps=rate).stride_length_m.sum() for side in SIDES]))
        print(f"   the zero-velocity detector's settings (still rate 20-80 deg/s, |acc| 0.05-0.2 g from 1 g) move "
              f"the distance between {min(spread):.2f} and {max(spread):.2f} m")
    n, f = reports["normal"], reports["fast"]
    print(f" consistency: one walkway, walked at two speeds: distance fast / normal = "
          f"{f.walking_distance_m / n.walking_distance_m:.3f}; speed fast / normal = "
          f"{f.mean_speed_m_s / n.mean_speed_m_s:.2f}; cadence fast / normal = "
          f"{f.timing['cadence_strides_per_min'] / n.timing['cadence_strides_per_min']:.2f}; "
          f"the same subject's standing load {n.events.standing_load_n:.0f} N and {f.events.standing_load_n:.0f} N")


def _median_time(fn, rounds: int) -> float:
    times = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def speed(rounds: int) -> bool:
    print("\n== speed: a 60 s recording (100 Hz, both insoles), this machine (shared with other jobs)")
    clip = make_clip(segments=[("stand", 2.0), ("walk", 58.0)], seed=7100)  # the baseline calibrates standing
    series = clip_series(clip)
    raw = clip.insole_100_imu_frame
    ours: List[float] = []
    base: List[float] = []
    for _ in range(rounds):  # alternating rounds
        ours.append(_median_time(lambda: analyse(series), 1))
        base.append(_median_time(lambda: to_world_frame(raw, 100.0), 1))
    t_ours, t_base = statistics.median(ours), statistics.median(base)
    print(f" analysis (events + both INS): median {t_ours * 1000:.1f} ms over {rounds} rounds "
          f"(min {min(ours) * 1000:.1f}, max {max(ours) * 1000:.1f}); baseline imu_frame.to_world_frame on the same "
          f"samples {t_base * 1000:.1f} ms; ratio {t_base / t_ours:.1f}x faster than the per-sample filter")
    from s2m_embedded.session_file import SessionRecorder, read_session_table

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "60s.txt"
        rec = SessionRecorder(path, {"Port": "benchmark"})
        for sample in clip.samples():
            rec.add(sample)
        rec.close()
        t_read = _median_time(lambda: series_from_recording(read_session_table(path)[0]), max(1, rounds // 2))
    print(f" reading the 60 s session file as `s2m gait` does (read_session_table, the OpenGo text parser): "
          f"{t_read * 1000:.0f} ms; reading + analysis {(t_read + t_ours) * 1000:.0f} ms")
    print(f" target: analysis of 60 s <= {SPEED_TARGET_S} s: {'met' if t_ours <= SPEED_TARGET_S else 'MISSED'}")
    return t_ours <= SPEED_TARGET_S


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--clips", type=int, default=6)
    p.add_argument("--seconds", type=float, default=40.0)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--shared", type=Path, default=Path(os.environ.get(
        "S2M_SHARED", Path(__file__).resolve().parent.parent.parent / "shared")))
    args = p.parse_args(argv)
    ok = synthetic(args.clips, args.seconds, random_schedule=False)
    synthetic(max(2, args.clips // 2), args.seconds, random_schedule=True)
    real(args.shared)
    ok = speed(args.rounds) and ok
    print(f"\nsynthetic targets and speed: {'all met' if ok else 'NOT all met'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
