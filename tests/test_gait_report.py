"""Gait report: pressure events, foot-mounted INS, `s2m gait`, against synthetic truth and real walks."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, shared_path

from firmware_bridge.errors import BridgeError
from firmware_bridge.features import SIDES
from firmware_bridge.foot_ins import foot_ins, prefix_product, qexp, qmul
from firmware_bridge.gait_events import detect_events, detect_foot, gait_timing, standing_load
from firmware_bridge.gait_report import InsoleSeries, analyse, series_from_recording
from firmware_bridge.gait_truth import compare
from firmware_bridge.imu_frame import quat_from_rotation_vector, quat_mul
from firmware_bridge.opengo import read_opengo
from firmware_bridge.synthetic import make_clip
from s2m_embedded.cli import main
from s2m_embedded.session_file import SessionRecorder

JSON_KEYS = {"steps", "walking_distance_m", "mean_speed_m_s", "cadence_strides_per_min"}
STEP_KEYS = {"side", "initial_contact_s", "toe_off_s", "stride_length_m", "stride_velocity_m_s"}
SCHEDULE = [("stand", 2.0), ("walk", 8.0), ("turn", 4.0), ("walk", 6.0), ("stop", 3.0)]


def clip_series(clip) -> dict:
    raw = clip.insole_100_imu_frame.astype(np.float64)
    return {s: InsoleSeries(s, clip.t_100, raw[:, 25 * i:25 * i + 25]) for i, s in enumerate(SIDES)}


@pytest.fixture(scope="module")
def clip():
    return make_clip(segments=SCHEDULE, seed=9001, residual_pressure=True)


@pytest.fixture(scope="module")
def clip_report(clip):
    return analyse(clip_series(clip))


def cli(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "s2m_embedded.cli", "gait", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout)


# ---- synthetic truth -------------------------------------------------------------------------------

def test_synthetic_events_strides_and_distance_against_truth(clip, clip_report):
    e = compare(clip_report, clip.t_100, clip.contact_100, clip.imu_pos_100)
    assert e.missed_events == 0 and e.extra_events == 0
    assert e.event_median_abs_ms <= 20.0
    for kind in ("IC", "TO"):
        assert abs(np.median(e.event_errors_ms[kind])) <= 20.0, kind
    assert len(e.stride_errors_pct) >= 20
    assert np.median(np.abs(e.stride_errors_pct)) <= 3.0
    assert abs(e.distance_error_pct) <= 3.0


def test_standing_load_is_body_weight(clip, clip_report):
    assert clip_report.events.standing_load_n == pytest.approx(clip.mass * 9.81, rel=0.02)


def test_standing_only_gives_no_events():
    still = make_clip(segments=[("stand", 6.0)], seed=9002, residual_pressure=True)
    report = analyse(clip_series(still))
    assert report.steps == []
    for foot in report.events.feet.values():
        assert len(foot.initial_contact_s) == 0 and len(foot.toe_off_s) == 0
    assert report.walking_distance_m < 0.05
    assert report.mean_speed_m_s is None
    assert all(v is None for k, v in report.timing.items() if k != "strides")


def test_generator_reads_like_a_real_insole(clip):
    """Raw IMU-frame samples at 100 Hz, both mountings, and a few newtons of in-shoe pressure in swing."""
    raw = clip.insole_100_imu_frame
    assert np.allclose(np.diff(clip.t_100), 0.01)
    for i in range(2):
        still = clip.contact_100[:, i] & (np.linalg.norm(raw[:, 25 * i + 19:25 * i + 22], axis=1) < 5)
        assert np.linalg.norm(raw[still, 25 * i + 16:25 * i + 19].mean(axis=0)) == pytest.approx(1.0, abs=0.03)
        assert raw[still, 25 * i + 18].mean() > 0.9  # z up out of the sole at rest, as the real walks
        swing = raw[~clip.contact_100[:, i], 25 * i + 22]
        assert 0 < np.percentile(swing, 90) < 25 and np.median(swing) < 8
    plain = make_clip(segments=[("walk", 3.0)], seed=9004)
    assert np.all(plain.insole_100_imu_frame[~plain.contact_100[:, 0], 22] == 0)


def test_timing_fractions_are_consistent(clip_report):
    t = clip_report.timing
    assert t["stance_fraction"] + t["swing_fraction"] == pytest.approx(1.0)
    assert 0.5 < t["stance_fraction"] < 0.75  # walking: stance is longer than swing
    assert 0.0 < t["double_support_fraction"] < 0.5
    assert t["step_s"] == pytest.approx(t["stride_s"] / 2, rel=0.1)
    assert t["cadence_strides_per_min"] == pytest.approx(60 / t["stride_s"])


# ---- hostile force series ----------------------------------------------------------------------------

def _square_gait(rng, n_strides=8, load=800.0):
    """A plain 100 Hz walk: each foot 0.65 s stance / 0.45 s swing, with noise; returns t, f, true ICs."""
    t = np.arange(0, n_strides * 1.1 + 1.0, 0.01)
    f = {}
    ics = {}
    for side, shift in (("L", 0.0), ("R", 0.55)):
        phase = (t - 0.5 - shift) % 1.1
        on = phase < 0.65
        force = np.where(on, load * 0.6 * np.sin(np.pi * np.clip(phase / 0.65, 0, 1)) ** 0.3, 0.0)
        f[side] = np.maximum(force + rng.normal(0, 4.0, len(t)), 0.0)
        ics[side] = 0.5 + shift + 1.1 * np.arange(-1, n_strides + 1)
    return t, f, ics


def test_partial_contacts_and_noise_make_no_events():
    rng = np.random.default_rng(1)
    t, f, ics = _square_gait(rng)
    clean = detect_foot("L", t, f["L"], 800.0)
    # a 70 N scuff in the middle of every swing, and a 12 N sock-pressure noise floor
    swing_mid = ics["L"] + 0.65 + 0.2
    scuffed = f["L"].copy()
    for tm in swing_mid:
        scuffed[np.abs(t - tm) < 0.03] += 70.0
    scuffed += np.abs(rng.normal(0, 6.0, len(t)))
    hostile = detect_foot("L", t, scuffed, 800.0)
    assert len(hostile.initial_contact_s) == len(clean.initial_contact_s) > 5
    np.testing.assert_allclose(hostile.initial_contact_s, clean.initial_contact_s, atol=0.012)


def test_lost_samples_are_bridged_and_long_gaps_split():
    rng = np.random.default_rng(2)
    t, f, _ = _square_gait(rng)
    full = detect_foot("R", t, f["R"], 800.0)
    lossy = f["R"].copy()
    lossy[rng.random(len(t)) < 0.05] = np.nan  # 5 % single lost samples
    bridged = detect_foot("R", t, lossy, 800.0)
    assert len(bridged.initial_contact_s) == len(full.initial_contact_s)
    np.testing.assert_allclose(bridged.initial_contact_s, full.initial_contact_s, atol=0.011)
    gap = f["R"].copy()
    gap[(t > 3.0) & (t < 4.5)] = np.nan  # 1.5 s of silence: nothing may be invented inside it
    split = detect_foot("R", t, gap, 800.0)
    inside = (split.initial_contact_s > 3.0) & (split.initial_contact_s < 4.5)
    assert not inside.any()
    assert not ((split.toe_off_s > 3.0) & (split.toe_off_s < 4.5)).any()


def test_bad_event_inputs_are_refused():
    t = np.arange(10) * 0.01
    with pytest.raises(BridgeError, match="increase"):
        detect_foot("L", t[::-1], np.ones(10), 100.0)
    with pytest.raises(BridgeError, match="two samples"):
        detect_foot("L", t, np.full(10, np.nan), 100.0)
    with pytest.raises(BridgeError, match="overlap"):
        standing_load(t, np.ones(10), t + 5.0, np.ones(10))
    with pytest.raises(BridgeError, match="zero throughout"):
        standing_load(t, np.zeros(10), t, np.zeros(10))


# ---- INS pieces --------------------------------------------------------------------------------------

def test_prefix_product_equals_sequential_product():
    rng = np.random.default_rng(3)
    r = rng.normal(0, 0.2, (37, 3))
    scan = prefix_product(qexp(r))
    q = (1.0, 0.0, 0.0, 0.0)
    for k in range(len(r)):
        q = quat_mul(q, quat_from_rotation_vector(tuple(r[k])))
        np.testing.assert_allclose(scan[k] * np.sign(scan[k, 0] * q[0]), q, atol=1e-12)
    np.testing.assert_allclose(qmul(scan[:-1], qexp(r[1:])), scan[1:], atol=1e-12)


def test_mirrored_left_insole_turns_the_right_way(clip):
    """The left insole is a mirror image: read as a right one it walks as far but turns the wrong way."""
    raw = clip.insole_100_imu_frame.astype(np.float64)
    ev = detect_events({s: (clip.t_100, raw[:, 25 * i + 22]) for i, s in enumerate(SIDES)})
    foot = ev.feet["L"]
    good = foot_ins("L", clip.t_100, raw[:, 16:19], raw[:, 19:22], foot.start_s, foot.end_s)
    wrong = foot_ins("R", clip.t_100, raw[:, 16:19], raw[:, 19:22], foot.start_s, foot.end_s)
    mids = (good.zupt[:, 0] + good.zupt[:, 1]) // 2
    forward = clip.imu_rot_100[mids, 0][:, :, 0].astype(np.float64)  # IMU x axis in the world
    true_yaw = np.unwrap(np.arctan2(forward[:, 0], forward[:, 2]))
    true_turn = np.degrees(true_yaw[-1] - true_yaw[0])
    assert abs(true_turn) > 40.0  # the schedule has a turn
    assert good.heading_change_deg.sum() == pytest.approx(true_turn, abs=5.0)
    assert wrong.heading_change_deg.sum() == pytest.approx(-true_turn, abs=5.0)
    # still, in stance, world acceleration is ~0
    assert np.abs(good.acc_world[mids]).max() < 0.3


def test_ins_refuses_bad_imu_input():
    t = np.arange(5) * 0.01
    with pytest.raises(BridgeError, match=r"\[n, 3\]"):
        foot_ins("L", t, np.zeros((5, 2)), np.zeros((5, 3)), np.zeros(0), np.zeros(0))
    acc = np.zeros((5, 3))
    acc[2, 1] = np.inf
    with pytest.raises(BridgeError, match="finite"):
        foot_ins("L", t, acc, np.zeros((5, 3)), np.zeros(0), np.zeros(0))


# ---- real walks (no truth: the vendor's own step events and physical consistency) -------------------

def _vendor_events(rec, side):
    word = "left" if side == "L" else "right"
    col = rec.extra[f"{word} steps[]"]
    ic_code, to_code = (11, 15) if side == "L" else (21, 25)
    return rec.t_s[col == ic_code], rec.t_s[col == to_code]


@pytest.fixture(scope="module")
def real_reports():
    out = {}
    for name in ("normal", "fast"):
        rec = read_opengo(shared_path("recordings", f"opengo_walk_{name}.txt"), fill="keep", trim=False)
        out[name] = (rec, analyse(series_from_recording(rec)))
    return out


def test_real_walks_events_agree_with_the_vendor_and_distances_agree(real_reports):
    for name, (rec, report) in real_reports.items():
        for side in SIDES:
            vic, vto = _vendor_events(rec, side)
            foot = report.events.feet[side]
            for vendor, ours, bound in ((vic, foot.initial_contact_s, 15.0), (vto, foot.toe_off_s, 30.0)):
                err = 1000 * (ours[np.argmin(np.abs(ours[None] - vendor[:, None]), axis=1)] - vendor)
                assert np.median(np.abs(err)) <= bound, (name, side, err)
    normal, fast = (real_reports[n][1] for n in ("normal", "fast"))
    # one walkway: the same distance at both speeds; fast is faster, with longer, quicker strides
    assert 9.0 < normal.walking_distance_m < 11.5
    assert fast.walking_distance_m == pytest.approx(normal.walking_distance_m, rel=0.05)
    assert fast.mean_speed_m_s > 1.3 * normal.mean_speed_m_s
    assert fast.timing["cadence_strides_per_min"] > normal.timing["cadence_strides_per_min"]
    for report in (normal, fast):
        assert report.foot_distance_m["L"] == pytest.approx(report.foot_distance_m["R"], rel=0.05)
        assert report.events.standing_load_n == pytest.approx(820, rel=0.03)  # one subject


# ---- the command -------------------------------------------------------------------------------------

def test_cli_json_on_a_real_recording(real_reports):
    path = shared_path("recordings", "opengo_walk_fast.txt")
    done = cli(str(path), "--json")
    assert done.returncode == 0, done.stderr
    doc = json.loads(done.stdout)
    assert set(doc) == JSON_KEYS
    assert len(doc["steps"]) >= 10
    for step in doc["steps"]:
        assert set(step) == STEP_KEYS
        assert step["side"] in ("L", "R")
        assert step["toe_off_s"] < step["initial_contact_s"]
    report = real_reports["fast"][1]
    assert doc["walking_distance_m"] == pytest.approx(report.walking_distance_m, abs=1e-3)
    assert doc["cadence_strides_per_min"] == pytest.approx(report.timing["cadence_strides_per_min"], abs=0.01)


def test_cli_table(capsys):
    assert main(["gait", str(shared_path("recordings", "opengo_walk_normal.txt"))]) == 0
    out = capsys.readouterr().out
    assert "walking distance" in out and "cadence" in out and "strides/min" in out
    assert len([line for line in out.splitlines() if line.lstrip().startswith(("L ", "R "))]) == 16


def test_cli_on_a_generated_session_file(tmp_path, clip, clip_report):
    """A synthetic clip as `s2m run --record` writes it (session format, times on the device clock)."""
    path = tmp_path / "session.txt"
    recorder = SessionRecorder(path, {"Port": "synthetic"})
    offset_us = 12_340_000
    lost = np.random.default_rng(5).random(2 * len(clip.t_100)) < 0.02  # 2 % of the samples never arrive
    for sample, gone in zip(clip.samples(), lost):
        sample.t_us += offset_us
        if not gone:
            recorder.add(sample)
    recorder.close()
    done = cli(str(path), "--json")
    assert done.returncode == 0, done.stderr
    doc = json.loads(done.stdout)
    truth = compare(clip_report, clip.t_100, clip.contact_100, clip.imu_pos_100)
    assert doc["walking_distance_m"] == pytest.approx(truth.distance_true_m, rel=0.03)
    ic = np.array([s["initial_contact_s"] for s in doc["steps"]])
    assert ic.min() > offset_us * 1e-6  # the recording's own time column
    ours = np.sort([s.initial_contact_s for s in clip_report.steps]) + offset_us * 1e-6
    assert len(ic) == len(ours)
    np.testing.assert_allclose(np.sort(ic), ours, atol=0.011)  # a lost sample moves an event by < 1 sample


def test_cli_plot(tmp_path, capsys):
    pytest.importorskip("matplotlib", reason="matplotlib is not installed: pip install -e .[plot]")
    path = shared_path("recordings", "opengo_walk_normal.txt")
    png = tmp_path / "gait.png"
    assert main(["gait", str(path), "--json", "--plot", str(png)]) == 0
    assert json.loads(capsys.readouterr().out)["walking_distance_m"] > 5
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not (tmp_path / "gait.png.partial").exists()


def _one_sided(tmp_path: Path) -> Path:
    names = [f"right pressure {i}[N/cm²]" for i in range(1, 17)] + [
        "right acceleration X[g]", "right acceleration Y[g]", "right acceleration Z[g]",
        "right angular X[dps]", "right angular Y[dps]", "right angular Z[dps]", "right total force[N]",
        "right center of pressure X[-0.5...+0.5]", "right center of pressure Y[-0.5...+0.5]"]
    p = tmp_path / "right_only.txt"
    p.write_text("# time\t" + "\t".join(names) + "\n" + "0.00\t" + "\t".join(["1"] * 25) + "\n", encoding="utf-8")
    return p


def test_cli_bad_input_one_line_exit_2(tmp_path, capsys):
    garbage = tmp_path / "garbage.txt"
    garbage.write_bytes(bytes(range(256)) * 4)
    empty_left = tmp_path / "left_silent.txt"
    clip = make_clip(segments=[("walk", 3.0)], seed=9003)
    recorder = SessionRecorder(empty_left, {})
    for sample in clip.samples():
        if sample.side == "R":
            recorder.add(sample)
    recorder.close()
    cases = [tmp_path / "missing.txt", _one_sided(tmp_path), empty_left, tmp_path]
    for path in cases:  # in-process: the same main() the command runs
        assert main(["gait", str(path)]) == 2, path
        out, err = capsys.readouterr()
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("s2m gait: error:"), (path, err)
        assert out == ""
    assert main(["gait", str(shared_path("recordings", "opengo_walk_fast.txt")), "--plot",
                 str(tmp_path / "no" / "x.png")]) == 2
    assert "folder" in capsys.readouterr().err
    done = cli(str(garbage))  # and once through the real command line
    assert done.returncode == 2, (done.stdout, done.stderr)
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("s2m gait: error:") and done.stdout == ""


def test_report_json_has_no_nan(clip_report):
    doc = clip_report.to_json()
    text = json.dumps(doc, allow_nan=False)
    assert "NaN" not in text
    assert math.isfinite(doc["walking_distance_m"])
    assert gait_timing(clip_report.events)["strides"] == clip_report.timing["strides"]


def test_replay_prints_the_insoles_distance_beside_the_root_path(tmp_path):
    from s2m_embedded.random_bundle import model_config, random_bundle

    config = model_config(hidden_dim=16, num_layers=1, transformer_n_heads=2, transformer_d_ff=24, input_T=20,
                          diffusion_T=2)
    bundle = random_bundle(tmp_path / "m.s2m.npz", config, seed=0, scale=0.1, random_normalizer=True)
    path = shared_path("recordings", "opengo_walk_fast.txt")
    done = subprocess.run([sys.executable, "-m", "s2m_embedded.cli", "replay", str(path), "--model", str(bundle),
                           "--steps", "1", "--quiet"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    line = next(x for x in done.stderr.splitlines() if "root path" in x)
    assert "insoles (s2m gait): 10.15 m walked in 12 steps" in line, line


@pytest.mark.parametrize("jump_s", [8.0, 1000.0])
def test_a_clock_gap_mid_walk_adds_no_distance_time_or_strides(tmp_path, jump_s):
    """The device clock jumps (or both insoles fall silent) while walking: `s2m gait` measures
    the walk on either side of the gap and nothing across it."""
    from dataclasses import replace

    segments = [("stand", 1.5), ("walk", 7.0), ("stand", 1.5), ("walk", 10.0)]
    samples = list(make_clip(20.0, seed=3, stand_first_s=1.5, segments=segments).samples())
    at_us = 6_000_000  # mid stride of the first walk
    shift = int(jump_s * 1e6)

    def report(name, rows):
        rec = SessionRecorder(tmp_path / name, {"Clock": "device"})
        for s in rows:
            assert rec.add(s)
        path = rec.close()
        proc = subprocess.run([sys.executable, "-m", "s2m_embedded.cli", "gait", str(path), "--json"], cwd=REPO,
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
        return json.loads(proc.stdout)

    plain = report("plain.txt", samples)
    jumped = report("jump.txt", [replace(s, t_us=s.t_us + shift) if s.t_us >= at_us else s for s in samples])
    t_gap = at_us / 1e6
    assert not [s for s in jumped["steps"] if s["toe_off_s"] < t_gap + jump_s and s["initial_contact_s"] > t_gap]
    # at most one stride per foot, the ones across the gap, is left out of the distance (mean of the feet)
    stride = max(s["stride_length_m"] or 0 for s in plain["steps"])
    assert plain["walking_distance_m"] - stride - 0.01 <= jumped["walking_distance_m"] <= plain["walking_distance_m"]
    assert jumped["mean_speed_m_s"] == pytest.approx(plain["mean_speed_m_s"], rel=0.03)
    assert jumped["cadence_strides_per_min"] == pytest.approx(plain["cadence_strides_per_min"], rel=0.02)
    assert len(jumped["steps"]) >= len(plain["steps"]) - 2
