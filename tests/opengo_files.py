"""OpenGo text exports generated from the shared recordings: variants, and large files for memory tests.

Used by the tests and by benchmarks/bench_opengo.py (which puts this folder on sys.path).
"""
from __future__ import annotations

from pathlib import Path
from typing import List, Sequence, Tuple


def split_export(path: Path) -> Tuple[List[str], List[str], List[List[str]]]:
    """(header lines, column names, data rows as cell lists) read naively."""
    lines = path.read_text(encoding="utf-8").splitlines()
    header = [line for line in lines if line.startswith("#")]
    names = header[-1][1:].strip().split("\t")
    rows = [line.split("\t") for line in lines if not line.startswith("#")]
    return header[:-1], names, rows


def write_export(path: Path, meta: Sequence[str], names: Sequence[str], rows: Sequence[Sequence[str]],
                 newline: str = "\n", bom: bool = False) -> Path:
    text = newline.join(list(meta) + ["# " + "\t".join(names)] + ["\t".join(r) for r in rows]) + newline
    path.write_bytes((("\ufeff" if bom else "") + text).encode("utf-8"))
    return path


def tile_export(source: Path, target: Path, min_bytes: int) -> Tuple[int, float]:
    """Write `source`'s rows again and again (times continued) until `target` has `min_bytes`;
    returns (data rows written, time of the last row)."""
    meta, names, rows = split_export(source)
    times = [float(r[0]) for r in rows]
    bodies = ["\t".join(r[1:]) for r in rows]
    period = times[-1] - times[0] + (times[1] - times[0])
    written = 0
    lap = 0
    last = 0.0
    with open(target, "w", encoding="utf-8", newline="\n") as f:
        f.write("\n".join(meta + ["# " + "\t".join(names)]) + "\n")
        size = f.tell()
        while size < min_bytes:
            shift = lap * period
            block = "".join(f"{t + shift:.2f}\t{b}\n" for t, b in zip(times, bodies))
            f.write(block)
            size += len(block.encode("utf-8"))
            written += len(rows)
            last = times[-1] + shift
            lap += 1
    return written, last
