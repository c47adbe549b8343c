"""OpenGo export variants generated from the shared recordings: event and text columns, reordered and
unknown columns, export rates 10..100 Hz, an insole absent for seconds, missing columns, damaged rows
past the first block, and a large export read with flat memory (in a subprocess)."""
from __future__ import annotations

import json
import math
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import List

import numpy as np
import pytest
from conftest import REPO
from opengo_files import split_export, tile_export, write_export

from firmware_bridge import BridgeError, read_opengo
from firmware_bridge.frames import stream_frames
from firmware_bridge.opengo import BLOCK_BYTES, MAX_EVENTS
from s2m_embedded.inputs import load_input

FAST = "opengo_walk_fast.txt"
NORMAL = "opengo_walk_normal.txt"
EVENT_NAMES = ["Left Events label[]", "Left Events[]", "Right Events label[]", "Right Events[]"]
VELOCITY_NAMES = ["left COP velocity[1]", "right COP velocity[1]"]


def pipeline_frames(rec) -> int:
    """Frames `s2m replay` gives the model for a recording (world frame, 30 Hz, gaps held)."""
    return len(stream_frames(rec.samples()))


def expected_frames(rec) -> int:
    """One frame every 1/30 s from the first kept row to the last: duration x 30, plus the first."""
    return int(math.floor((rec.t_s[-1] - rec.t_s[0]) * 30 + 1e-6)) + 1


def with_events(recordings_dir: Path, tmp_path: Path) -> tuple:
    """FAST with the OpenGo event columns (mostly empty, 'Event' and a number on marked rows) and CoP
    velocity columns, placed after the time column as the software does."""
    meta, names, rows = split_export(recordings_dir / FAST)
    marks = {150: ("L", "1"), 400: ("R", "2"), 700: ("L", "3")}
    out: List[List[str]] = []
    for i, r in enumerate(rows):
        cells = ["", "", "", ""]
        if i in marks:
            side, value = marks[i]
            k = 0 if side == "L" else 2
            cells[k:k + 2] = ["Event", value]
        velocity = [f"{0.01 * i:.2f}" if r[1].strip() else "", f"{-0.01 * i:.2f}" if r[26].strip() else ""]
        out.append([r[0]] + cells + velocity + r[1:])
    path = write_export(tmp_path / "events.txt", meta + ["# Firmware: 01.02.03"], [names[0]] + EVENT_NAMES
                        + VELOCITY_NAMES + names[1:], out)
    return path, [(float(rows[i][0]), side, "Event", float(v)) for i, (side, v) in sorted(marks.items())]


def test_event_and_text_columns_are_kept_not_refused(recordings_dir: Path, tmp_path: Path) -> None:
    path, marked = with_events(recordings_dir, tmp_path)
    rec, plain = read_opengo(path), read_opengo(recordings_dir / FAST)
    assert np.array_equal(rec.raw, plain.raw) and np.array_equal(rec.valid, plain.valid)
    assert [tuple(e) for e in rec.events] == marked
    assert rec.events[0].side == "L" and rec.events[0].label == "Event" and rec.events[0].value == 1.0
    assert rec.meta["Firmware"] == "01.02.03" and rec.meta["Size"] == "7"
    assert set(rec.extra) == {"right steps[]", "left steps[]", *VELOCITY_NAMES}
    velocity = rec.extra["left COP velocity[1]"]
    assert velocity[0] == pytest.approx(0.6) and len(velocity) == len(rec)
    assert pipeline_frames(rec) == expected_frames(rec) == 284
    # an event label that is not "Event", a value that is text: kept as text
    meta, names, rows = split_export(path)
    rows[500][3:5] = ["heel strike", "left foot #2"]
    odd = read_opengo(write_export(tmp_path / "odd.txt", meta, names, rows))
    assert ("R", "heel strike", "left foot #2") in [(e.side, e.label, e.value) for e in odd.events]


def test_replay_writes_the_events_into_npz_and_jsonl(recordings_dir: Path, tmp_path: Path) -> None:
    path, marked = with_events(recordings_dir, tmp_path)
    npz, jsonl = tmp_path / "walk.npz", tmp_path / "walk.jsonl"
    result = subprocess.run([sys.executable, "-m", "s2m_embedded.cli", "replay", str(path), "--steps", "1",
                             "--quiet", "-o", str(npz), "-o", str(jsonl)], capture_output=True, text=True,
                            timeout=120, cwd=REPO)
    assert result.returncode == 0, result.stderr
    with np.load(npz) as data:
        events = json.loads(str(data["events"]))
        t = data["t"]
        assert len(t) == len(load_input(path).frames)  # a pose for every frame replay made of the export
    assert [(e["t"], e["side"], e["label"], e["value"]) for e in events] == [tuple(m) for m in marked]
    for e in events:
        assert abs(t[e["frame"]] - e["t"]) <= 1 / 60 + 1e-9
    lines = [json.loads(line) for line in jsonl.read_text().splitlines()]
    tagged = {line["frame"]: line["events"] for line in lines if "events" in line}
    assert sorted(tagged) == [e["frame"] for e in events]
    assert tagged[events[1]["frame"]] == [{"t": marked[1][0], "side": "R", "label": "Event", "value": 2.0}]


def test_reordered_and_unknown_columns(recordings_dir: Path, tmp_path: Path) -> None:
    meta, names, rows = split_export(recordings_dir / NORMAL)
    rng = np.random.default_rng(3)
    extra_names = ["Notes[]", "custom gauge[V]", "mixed"]
    extra_rows = [["walking here" if i % 7 else "", f"{i * 0.25:.2f}", "n/a" if i % 3 else str(i)]
                  for i in range(len(rows))]
    all_names = names + extra_names
    all_rows = [r + e for r, e in zip(rows, extra_rows)]
    order = [0] + (1 + rng.permutation(len(all_names) - 1)).tolist()
    path = write_export(tmp_path / "shuffled.txt", meta, [all_names[i] for i in order],
                        [[r[i] for i in order] for r in all_rows], newline="\r\n")
    rec, plain = read_opengo(path), read_opengo(recordings_dir / NORMAL)
    assert np.array_equal(rec.raw, plain.raw) and np.array_equal(rec.t_s, plain.t_s)
    assert np.all(np.isnan(rec.extra["Notes[]"]))
    first = int(round(plain.t_s[0] * 100))  # row index of the first kept row
    assert rec.extra["custom gauge[V]"][0] == pytest.approx(first * 0.25)
    index = first + np.arange(len(rec))
    assert np.array_equal(rec.extra["mixed"], np.where(index % 3 == 0, index, np.nan), equal_nan=True)
    assert rec.events == []


@pytest.mark.parametrize("rate", [10, 25, 50, 100])
def test_any_export_rate(recordings_dir: Path, tmp_path: Path, rate: int) -> None:
    meta, names, rows = split_export(recordings_dir / NORMAL)
    step = 100 // rate
    on_grid = [r for r in rows if round(float(r[0]) * 100) % step == 0]  # the ticks a slower export has
    path = write_export(tmp_path / f"r{rate}.txt", meta, names, on_grid)
    rec = read_opengo(path)
    assert rec.rate_hz == rate
    assert np.all(np.diff(rec.sequence) >= 1)
    assert pipeline_frames(rec) == expected_frames(rec)
    frames = stream_frames(rec.samples())
    assert np.isfinite(frames.features).all() and frames.t_s[0] == pytest.approx(rec.t_s[0])


def test_an_insole_absent_for_seconds(recordings_dir: Path, tmp_path: Path) -> None:
    meta, names, rows = split_export(recordings_dir / NORMAL)
    cut = [list(r) for r in rows]
    for r in cut:
        t = float(r[0])
        if t < 3.0:
            r[1:26] = [""] * 25  # left switched on 3 s late
        if t > 15.0:
            r[26:51] = [""] * 25  # right switched off 2.5 s early
        if 7.0 <= t < 9.0:
            r[26:51] = [""] * 25  # right silent for 2 s in the middle
    path = write_export(tmp_path / "absent.txt", meta, names, cut)
    rec = read_opengo(path)
    assert rec.t_s[0] == pytest.approx(3.0) and rec.t_s[-1] == pytest.approx(15.0)
    assert not rec.valid[(rec.t_s >= 7.0) & (rec.t_s < 9.0), 1].any()
    frames = stream_frames(rec.samples())
    assert len(frames) == expected_frames(rec) == 361
    held = (frames.flags & 2) != 0  # FLAG_INPUT_HELD: the silent right insole's last features held
    assert held[(frames.t_s > 7.3) & (frames.t_s < 8.9)].all() and not held[frames.t_s < 6.9].any()
    untrimmed = read_opengo(path, trim=False)
    assert untrimmed.t_s[0] == 0.0 and not untrimmed.valid[untrimmed.t_s < 3.0, 0].any()


def test_missing_columns_are_all_named_on_one_line(recordings_dir: Path, tmp_path: Path) -> None:
    meta, names, rows = split_export(recordings_dir / FAST)
    gone = [names.index(n) for n in ("left pressure 3[N/cm²]", "right total force[N]", "right angular Y[dps]")]
    keep = [i for i in range(len(names)) if i not in gone]
    path = write_export(tmp_path / "lacking.txt", meta, [names[i] for i in keep], [[r[i] for i in keep] for r in rows])
    with pytest.raises(BridgeError) as err:
        read_opengo(path)
    message = str(err.value)
    assert "\n" not in message and "lacking.txt:9:" in message
    for key in ("'left pressure 3'", "'right total force'", "'right angular y'"):
        assert key in message


def test_damaged_rows_past_the_first_block_name_their_line(recordings_dir: Path, tmp_path: Path) -> None:
    big = tmp_path / "big.txt"
    rows_written, _ = tile_export(recordings_dir / FAST, big, 3 * BLOCK_BYTES)
    lines = big.read_text(encoding="utf-8").split("\n")
    target = len(lines) - 200  # a line in the last block
    cells = lines[target - 1].split("\t")
    cells[30] = "1.5e"
    lines[target - 1] = "\t".join(cells)
    big.write_text("\n".join(lines), encoding="utf-8")
    with pytest.raises(BridgeError, match=rf"big.txt:{target}: column 'right pressure 5\[N/cm²\]': '1.5e'"):
        read_opengo(big)
    # a decimal comma and a short last line without a newline are read (the slow path of a block)
    cells[30] = "1,5"
    lines[target - 1] = "\t".join(cells)
    last_t = float(lines[-2].split("\t")[0])
    big.write_text("\n".join(lines[:-1] + [f"{last_t + 0.01:.2f}\t5.0"]), encoding="utf-8")
    rec = read_opengo(big, trim=False)
    assert len(rec) == rows_written + 1 and rec.t_s[-1] == pytest.approx(last_t + 0.01)
    assert not rec.valid[-1].any()
    row = int(np.argmin(np.abs(rec.t_s - float(cells[0]))))
    assert rec.raw[row, 29] == 1.5


def test_a_large_export_is_read_with_flat_memory(recordings_dir: Path, tmp_path: Path) -> None:
    """Peak RSS of read_opengo plus a pass over every row, in a fresh process, for a 0.6 MB and a
    100 MB export: the difference stays far below the size of the file's table (200 B a row)."""
    big = tmp_path / "big.txt"
    rows, _ = tile_export(recordings_dir / NORMAL, big, 100 << 20)
    probe = textwrap.dedent("""
        import sys
        from firmware_bridge import read_opengo
        rec = read_opengo(sys.argv[1])
        n = sum(len(b.t_s) for b in rec.blocks())
        # VmHWM: this process's peak since exec (ru_maxrss also counts the parent's pages before it)
        with open("/proc/self/status") as f:
            kib = next(line.split()[1] for line in f if line.startswith("VmHWM:"))
        print(n, len(rec.events), kib)
    """)

    def peak(path: Path) -> tuple:
        out = subprocess.run([sys.executable, "-c", probe, str(path)], capture_output=True, text=True,
                             timeout=300, cwd=REPO)
        assert out.returncode == 0, out.stderr
        n, _, kib = out.stdout.split()
        return int(n), int(kib) / 1024

    n_small, small_mb = peak(recordings_dir / NORMAL)
    n_big, big_mb = peak(big)
    assert n_small == 1695 and n_big > 50 * n_small and n_big <= rows
    table_mb = n_big * 220 / 2**20  # what holding the rows would take
    assert big_mb - small_mb < 60 and big_mb < 300, (small_mb, big_mb, table_mb)


def test_rows_that_leave_out_trailing_empty_cells(recordings_dir: Path, tmp_path: Path) -> None:
    meta, names, rows = split_export(recordings_dir / NORMAL)
    names = names + ["Left Events label[]", "Left Events[]", "Notes[]"]
    ragged = []
    for i, r in enumerate(rows):
        cells = list(r) + (["Event", str(i), "a note"] if i % 100 == 7 else [])
        while cells and not cells[-1]:
            cells.pop()  # an exporter that stops at a row's last value
        ragged.append(cells)
    rec, plain = read_opengo(write_export(tmp_path / "ragged.txt", meta, names, ragged)), read_opengo(
        recordings_dir / NORMAL)
    assert np.array_equal(rec.raw, plain.raw) and np.array_equal(rec.valid, plain.valid)
    assert [e.value for e in rec.events] == [float(i) for i in range(7, len(rows), 100)]
    assert np.array_equal(rec.extra["right steps[]"], plain.extra["right steps[]"], equal_nan=True)


def test_events_are_bounded(recordings_dir: Path, tmp_path: Path) -> None:
    """An export marking an event on every row keeps the first MAX_EVENTS and counts the rest."""
    tiled = tmp_path / "tiled.txt"
    tile_export(recordings_dir / FAST, tiled, 4 << 20)  # about 12 700 rows
    meta, names, rows = split_export(tiled)
    marked = [[r[0], "Event", str(i)] + r[1:] for i, r in enumerate(rows)]
    path = write_export(tmp_path / "marked.txt", meta, [names[0], "Left Events label[]", "Left Events[]"] + names[1:],
                        marked)
    rec = read_opengo(path)
    assert len(rec.events) == MAX_EVENTS and rec.events_omitted == len(rows) - MAX_EVENTS
    assert rec.events[-1].value == MAX_EVENTS - 1


def test_a_growing_file_is_read_up_to_where_it_was(recordings_dir: Path, tmp_path: Path) -> None:
    meta, names, rows = split_export(recordings_dir / FAST)
    path = write_export(tmp_path / "growing.txt", meta, names, rows[:500])
    size = path.stat().st_size
    upto, whole = read_opengo(path, trim=False, end_offset=size), read_opengo(path, trim=False)
    with open(path, "a", encoding="utf-8") as f:
        f.write("\t".join(rows[500]) + "\n")  # a session still writing its recording
    assert len(upto.raw) == 500 and upto.t_last == float(rows[499][0])
    with pytest.raises(BridgeError, match="growing.txt: the file changed after it was read"):
        list(whole.samples())
