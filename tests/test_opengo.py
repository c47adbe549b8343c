"""Reading Moticon OpenGo text exports: header, columns by name, empty cells, fill and trim, samples."""
from __future__ import annotations

from pathlib import Path
from typing import List

import numpy as np
import pytest

from firmware_bridge import BridgeError, read_opengo
from firmware_bridge.opengo import Recording, column_key

FAST = "opengo_walk_fast.txt"
NORMAL = "opengo_walk_normal.txt"


def split_file(path: Path) -> tuple:
    """(header lines, column names, data rows as cell lists) read naively, for comparisons."""
    lines = path.read_text(encoding="utf-8").splitlines()
    header = [line for line in lines if line.startswith("#")]
    names = header[-1][1:].strip().split("\t")
    rows = [line.split("\t") for line in lines if not line.startswith("#")]
    return header[:-1], names, rows


def write_export(path: Path, meta: List[str], names: List[str], rows: List[List[str]], newline: str = "\n",
                 bom: bool = False) -> Path:
    text = newline.join(meta + ["# " + "\t".join(names)] + ["\t".join(r) for r in rows]) + newline
    path.write_bytes((("\ufeff" if bom else "") + text).encode("utf-8"))
    return path


def test_header_metadata_rate_and_layout(recordings_dir: Path) -> None:
    rec = read_opengo(recordings_dir / FAST)
    assert rec.meta["Start time"] == "27.09.2023 10:22:31.707"
    assert rec.meta["Duration"] == "00:10.059"
    assert rec.meta["Sensor insoles"] == "Left SN5968, Right SN9171"
    assert rec.meta["Size"] == "7" and rec.meta["Tag"] == "fast"
    assert rec.rate_hz == 100.0
    assert rec.raw.dtype == np.float32 and rec.raw.shape == (len(rec.t_s), 50)
    assert rec.t_s.dtype == np.float64 and rec.valid.shape == (len(rec.t_s), 2)
    assert set(rec.extra) == {"right steps[]", "left steps[]"}
    # the file's columns are already in the dataset layout: compare with a positional read
    _, names, rows = split_file(recordings_dir / FAST)
    by_time = {round(float(r[0]), 2): r for r in rows}
    for i in (0, 100, 500, len(rec.t_s) - 1):
        cells = by_time[round(float(rec.t_s[i]), 2)]
        expected = np.array([float(c) for c in cells[1:51]], np.float32)
        assert np.array_equal(rec.raw[i], expected)
    assert column_key(names[17]) == "left acceleration x"


def test_one_sided_start_is_trimmed(recordings_dir: Path) -> None:
    untrimmed = read_opengo(recordings_dir / FAST, trim=False)
    assert len(untrimmed.t_s) == 1007 and untrimmed.t_s[0] == 0.0
    assert not untrimmed.valid[:60, 0].any() and untrimmed.valid[:60, 1].all()
    trimmed = read_opengo(recordings_dir / FAST)
    assert trimmed.t_s[0] == pytest.approx(0.6) and trimmed.valid[0].all() and trimmed.valid[-1].all()
    assert len(trimmed.t_s) == 1007 - 60
    normal = read_opengo(recordings_dir / NORMAL)  # starts without left, ends without right
    assert normal.t_s[0] == pytest.approx(0.5) and normal.t_s[-1] == pytest.approx(17.45)
    assert normal.valid[0].all() and normal.valid[-1].all()
    assert len(trimmed.extra["left steps[]"]) == len(trimmed.t_s)


def test_fill_policies(recordings_dir: Path) -> None:
    dup = read_opengo(recordings_dir / FAST, fill="duplicate")
    keep = read_opengo(recordings_dir / FAST, fill="keep")
    drop = read_opengo(recordings_dir / FAST, fill="drop")
    assert np.array_equal(dup.valid, keep.valid) and np.array_equal(dup.t_s, keep.t_s)
    holes = np.nonzero(~dup.valid[:, 0])[0]
    assert len(holes) == 8  # a 6-row hole and two single rows on the left
    for i in holes:
        assert np.all(np.isnan(keep.raw[i, :25]))
        previous = max(j for j in range(i) if dup.valid[j, 0])
        assert np.array_equal(dup.raw[i, :25], dup.raw[previous, :25])
        assert np.array_equal(dup.raw[i, 25:], keep.raw[i, 25:])
    assert not np.isnan(dup.raw).any()
    assert drop.valid.all() and len(drop.t_s) == dup.valid.all(axis=1).sum()
    assert np.array_equal(drop.raw, dup.raw[dup.valid.all(axis=1)])
    # frames are built from real samples only, so duplicate and keep agree
    assert np.array_equal(dup.frames(), keep.frames(), equal_nan=True)
    untrimmed = read_opengo(recordings_dir / FAST, fill="duplicate", trim=False)
    assert np.array_equal(untrimmed.raw[0, :25], untrimmed.raw[60, :25])  # held back to the start
    with pytest.raises(BridgeError, match="fill policy 'zero'"):
        read_opengo(recordings_dir / FAST, fill="zero")


def test_samples_are_the_real_cells_in_time_order(recordings_dir: Path) -> None:
    rec = read_opengo(recordings_dir / NORMAL, trim=False)
    samples = list(rec.samples())
    assert len(samples) == int(rec.valid.sum())
    keys = [(s.t_us, s.side) for s in samples]
    assert keys == sorted(keys)  # time order, "L" < "R" at equal times
    t_us = np.round(rec.t_s * 1e6).astype(np.int64)
    row_of = {int(t): i for i, t in enumerate(t_us)}
    for s in samples[::97]:
        i = row_of[s.t_us]
        off = 0 if s.side == "L" else 25
        assert np.array_equal(s.features(), rec.raw[i, off:off + 25])
        assert s.seq == round(rec.t_s[i] * 100) % 65536
    # the export skips one tick (a 20 ms step at 16.43 s): that shows as a sequence jump of 2
    right = [s for s in samples if s.side == "R"]
    jumps = [(b.seq - a.seq) % 65536 for a, b in zip(right, right[1:])]
    rows = np.nonzero(rec.valid[:, 1])[0]
    missing_inside = int((~rec.valid[rows[0]:rows[-1], 1]).sum())  # 8 empty cells, 5 more at the end
    assert missing_inside == 8
    assert sum(j - 1 for j in jumps) == missing_inside + 1


def test_sequence_wraps_at_16_bits() -> None:
    t = np.array([0.0, 0.01, 655.36, 655.37])
    rec = Recording(meta={}, rate_hz=100.0, t_s=t, raw=np.zeros((4, 50), np.float32),
                    valid=np.array([[True, False]] * 4))
    assert [s.seq for s in rec.samples()] == [0, 1, 0, 1]


def test_columns_found_by_name_not_position(recordings_dir: Path, tmp_path: Path) -> None:
    meta, names, rows = split_file(recordings_dir / FAST)
    rng = np.random.default_rng(7)
    order = [0] + (1 + rng.permutation(len(names) - 1)).tolist()  # time stays first
    shuffled = write_export(tmp_path / "shuffled.txt", meta, [names[i] for i in order],
                            [[r[i] for i in order] for r in rows])
    a, b = read_opengo(recordings_dir / FAST), read_opengo(shuffled)
    assert np.array_equal(a.raw, b.raw) and np.array_equal(a.valid, b.valid) and a.meta == b.meta
    assert all(np.array_equal(a.extra[k], b.extra[k], equal_nan=True) for k in a.extra)
    # an extra column such as CoP velocity is kept, other spellings of names are accepted
    renamed = [n.replace("left total force[N]", "Left  Total Force [N]") for n in names] + [
        "left center of pressure velocity[m/s]"]
    extra_rows = [r[:len(names)] + [str(i * 0.5)] for i, r in enumerate(rows)]
    crlf = write_export(tmp_path / "renamed.txt", meta, renamed, extra_rows, newline="\r\n", bom=True)
    c = read_opengo(crlf)
    assert np.array_equal(a.raw, c.raw)
    assert c.extra["left center of pressure velocity[m/s]"][0] == pytest.approx(60 * 0.5)


def test_not_an_opengo_export(recordings_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(BridgeError, match=r"LICENSE.*no '# time' column line") as err:
        read_opengo(recordings_dir / "LICENSE-Apache-2.0.txt")
    assert "\n" not in str(err.value)
    csv = tmp_path / "export.csv"
    csv.write_text("# time,left pressure 1[N/cm²]\n0.00,1.0\n", encoding="utf-8")
    with pytest.raises(BridgeError, match=r"export.csv:1: .*lacks 'left pressure 1'.*tab-separated") as err:
        read_opengo(csv)
    assert "and 46 more of the 50" in str(err.value) and len(str(err.value)) < 300  # one readable line
    meta, names, rows = split_file(recordings_dir / FAST)
    gone = names.index("right angular Z[dps]")
    no_gyro = write_export(tmp_path / "no_gyro.txt", meta, names[:gone] + names[gone + 1:],
                           [r[:gone] + r[gone + 1:] for r in rows])
    with pytest.raises(BridgeError, match=r"no_gyro.txt:9: .*lacks 'right angular z'"):
        read_opengo(no_gyro)
    with pytest.raises(BridgeError, match="cannot read the recording"):
        read_opengo(tmp_path / "absent.txt")
    empty = tmp_path / "empty.txt"
    empty.write_text("", encoding="utf-8")
    with pytest.raises(BridgeError, match="no '# time' column line"):
        read_opengo(empty)


def test_damaged_rows_name_the_line(recordings_dir: Path, tmp_path: Path) -> None:
    meta, names, rows = split_file(recordings_dir / FAST)
    bad = [list(r) for r in rows]
    bad[100][17] = "abc"  # data row 100 is file line 9 + 101
    with pytest.raises(BridgeError, match=r"bad.txt:110: column 'left acceleration X\[g\]': 'abc'"):
        read_opengo(write_export(tmp_path / "bad.txt", meta, names, bad))
    back = [list(r) for r in rows]
    back[200][0] = back[199][0]
    with pytest.raises(BridgeError, match=r"back.txt:210: time 1.99 does not increase"):
        read_opengo(write_export(tmp_path / "back.txt", meta, names, back))
    units = [n.replace("left acceleration Y[g]", "left acceleration Y[m/s²]") for n in names]
    with pytest.raises(BridgeError, match=r"units.txt:9: .*\[m/s²\], expected \[g\]"):
        read_opengo(write_export(tmp_path / "units.txt", meta, units, rows))
    one_sided = [r[:26] + [""] * 25 + r[51:] for r in rows]
    with pytest.raises(BridgeError, match="no row has samples of both insoles.*trim=False"):
        read_opengo(write_export(tmp_path / "left_only.txt", meta, names, one_sided))
    left_only = read_opengo(tmp_path / "left_only.txt", trim=False)
    assert not left_only.valid[:, 1].any()
    assert np.all(left_only.frame_flags()[:, 1] == 2)  # right MISSING in every frame


def test_frames_from_a_recording(recordings_dir: Path) -> None:
    rec = read_opengo(recordings_dir / FAST)
    frames, flags = rec.frames(return_flags=True)
    assert frames.shape == (284, 50) and frames.dtype == np.float32  # (10.06 - 0.60) * 30 + 1
    assert flags.shape == (284, 2) and np.array_equal(flags, rec.frame_flags())
    assert np.array_equal(frames[0], rec.raw[0])  # the first frame sits on the first row
    assert not np.isnan(frames).any()
    assert np.all(frames[:, 0:16] >= 0) and np.all(np.abs(frames[:, 23:25]) <= 0.5)
    assert rec.frames(rate=10.0).shape == (95, 50)
