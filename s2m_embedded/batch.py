"""Replay a whole corpus: every recording found, the same options and code path as `s2m replay`.

A task is one recording: read (inputs.load_input) and replayed by the function `s2m replay` uses
(replay.replay_input: window by window with the contact stage, its pose files written whole and
atomically under OUTDIR with the input's relative name, checked by contact.consistency for skate
in stance and contact agreement, and measured against the insoles' own gait report: walking
distance vs the root path), so a batch output is bit for bit the replay's. The task's row
(frames, duration, model sha256, options, time, figures, error) goes to `summary.csv` and
`summary.json`, and into a sidecar `NAME.batch.json` written after the outputs:
a recording whose sidecar holds the same bundle sha256 and options, with its outputs present, is
skipped on the next run. A failing recording becomes a row with its error; the others go on.

Tasks run in this process (`jobs=1`), in N local worker processes (spawn/forkserver, each loading
the model once, single-threaded, so N recordings proceed at once without oversubscribing the
cores) or on a Dask cluster (`scheduler`, dask.distributed imported only then): the bundle bytes
are scattered to every worker once, each task ships its recording's bytes and gets its output
files' bytes back, so workers need no shared file system.

An interrupt (Ctrl-C, SIGTERM) cancels the tasks not started, stops the ones running (their
temporary files are removed; every output appears complete or not at all) and writes the summary
of what finished.
"""
from __future__ import annotations

import argparse
import concurrent.futures as cf
import contextlib
import csv
import hashlib
import io
import json
import math
import multiprocessing
import os
import shutil
import signal
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, Iterator, List, Optional, Sequence, TextIO, Tuple

import numpy as np

from . import __version__
from .atomic import atomic_file
from .errors import S2MError

SUMMARY_FIELDS = (
    "recording", "status", "kind", "frames", "duration_s", "model_sha256", "options", "time_s", "speed_x",
    "skate_cm_s", "agreement_pct", "raw_skate_cm_s", "raw_agreement_pct", "root_path_m", "insoles_distance_m",
    "insoles_steps", "distance_ratio", "outputs", "error",
)
COMPARE_FIELDS = (
    "compare_sha256", "joints_mean_cm", "joints_max_cm", "root_end_cm", "b_root_path_m", "b_skate_cm_s",
    "b_agreement_pct", "root_path_diff_m", "skate_diff_cm_s", "agreement_diff_pct",
)
FORMATS = ("npz", "bvh", "jsonl")
SIDECAR_SUFFIX = ".batch.json"
SESSION_SUFFIXES = (".txt", ".tsv", ".csv")  # OpenGo exports and `s2m run --record` files


# ---- the corpus --------------------------------------------------------------------------------

@dataclass
class Task:
    """One recording: where it is, the relative name its outputs take under OUTDIR."""

    source: Path
    rel: Path  # relative name of the input (its outputs: the same with their extensions)
    size: int = 0


def _is_recording(path: Path) -> bool:
    """An OpenGo export or a session recording: text whose first lines are '#' headers; a `.npz`
    with `insole` counts only when named on the command line (a folder's `.npz` may be outputs)."""
    if path.suffix.lower() not in SESSION_SUFFIXES or path.name.startswith("."):
        return False
    try:
        with open(path, "rb") as f:
            head = f.read(64)
    except OSError:
        return True  # listed, so that the error is reported in the summary
    return head.lstrip(b"\xef\xbb\xbf").startswith(b"#")


def find_recordings(inputs: Sequence[str], outdir: Path) -> List[Task]:
    """Files given as they are; folders searched recursively (OUTDIR itself left out). A file's
    relative name is its name; a folder's files keep their path below the folder."""
    out_resolved = outdir.resolve()
    tasks: List[Task] = []
    for arg in inputs:
        p = Path(arg)
        if p.is_dir():
            for f in sorted(p.rglob("*")):
                if not f.is_file() or out_resolved in f.resolve().parents or not _is_recording(f):
                    continue
                tasks.append(Task(f, f.relative_to(p)))
        elif p.exists():
            tasks.append(Task(p, Path(p.name)))
        else:
            raise S2MError(f"{p}: no such recording or folder")
    seen: Dict[str, Path] = {}
    for t in tasks:
        key = str(t.rel.with_suffix(""))
        if key in seen:
            raise S2MError(f"{t.source} and {seen[key]} would both write {outdir / t.rel.with_suffix('')}.*: "
                           "give their folders separately in different runs, or rename one")
        seen[key] = t.source
        with contextlib.suppress(OSError):
            t.size = t.source.stat().st_size
    if not tasks:
        raise S2MError(f"no recordings found in {', '.join(inputs)} (OpenGo exports, session files, .npz)")
    return tasks


def output_paths(outdir: Path, rel: Path, formats: Sequence[str]) -> List[Path]:
    base = outdir / rel
    return [base.with_name(f"{base.stem}.{fmt}") for fmt in formats]


def sidecar_path(outdir: Path, rel: Path) -> Path:
    base = outdir / rel
    return base.with_name(base.stem + SIDECAR_SUFFIX)


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# ---- one recording -----------------------------------------------------------------------------

def _finite(x: Any, digits: int = 4) -> Optional[float]:
    if x is None:
        return None
    x = float(x)
    return round(x, digits) if math.isfinite(x) else None


def replay_recording(model: Any, model_file: Path, source: Path, outputs: Sequence[Path],
                     options: Dict[str, Any]) -> Tuple[Dict[str, Any], Any]:
    """`s2m replay` on one recording (replay.replay_input, the same steps): (row of figures, the Motion)."""
    from .inputs import load_input
    from .replay import replay_input
    from .sequence import FPS

    t0 = time.monotonic()
    data = load_input(source, options.get("gain"), options.get("calibration"), options.get("max_gap"))
    sampling = argparse.Namespace(**{k: options.get(k) for k in ("steps", "sampler", "w", "seed", "hop", "seam_blend")},
                                  vertical_th=bool(options.get("vertical_th")), contact=options.get("contact", "ins"))
    result = replay_input(model, model_file, data, sampling, list(outputs), command="s2m batch", source=source,
                          skeleton=options.get("skeleton"))
    if result.failed:
        raise S2MError("; ".join(f"output {p} failed ({r})" for p, r in result.failed.items()))
    checks = result.checks
    raw = result.raw_checks if result.raw_checks is not None else checks
    F = len(data.frames)
    distance, root_path = result.insoles_distance_m, result.root_path_m
    wall = time.monotonic() - t0
    row: Dict[str, Any] = {
        "status": "ok", "kind": data.kind, "frames": F, "duration_s": round(F / FPS, 3),
        "steps": int(result.info["steps"]), "time_s": round(wall, 3),
        "speed_x": _finite(F / FPS / max(wall, 1e-9), 2),
        "skate_cm_s": _finite(checks["skate"]), "agreement_pct": _finite(checks["agreement"], 2),
        "raw_skate_cm_s": _finite(raw["skate"]), "raw_agreement_pct": _finite(raw["agreement"], 2),
        "root_path_m": _finite(root_path), "insoles_distance_m": _finite(distance),
        "insoles_steps": result.insoles_steps,
        "distance_ratio": _finite(root_path / distance, 3) if distance else None,
        "outputs": [p.name for p in result.written], "error": "",
    }
    if result.insoles_note:
        row["insoles_note"] = result.insoles_note
    if result.metrics is not None:
        row["metrics"] = {k: _finite(v) for k, v in result.metrics.items()}
    return row, result.motion


def compare_motions(a: Any, b: Any, row_a: Dict[str, Any], row_b: Dict[str, Any]) -> Dict[str, Any]:
    """Differences of bundle B's reconstruction against A's on the same recording and noise."""
    ja = np.asarray(a.global_joints, np.float64)
    jb = np.asarray(b.global_joints, np.float64)
    d = np.linalg.norm(ja - jb, axis=-1) * 100.0  # [F, 22] cm
    ra, rb = np.asarray(a.root, np.float64), np.asarray(b.root, np.float64)

    def diff(key: str) -> Optional[float]:
        x, y = row_a.get(key), row_b.get(key)
        return None if x is None or y is None else _finite(y - x)

    return {
        "joints_mean_cm": _finite(d.mean()), "joints_max_cm": _finite(d.max()),
        "root_end_cm": _finite(np.linalg.norm((rb[-1] - ra[-1])[[0, 2]]) * 100.0),
        "b_root_path_m": row_b.get("root_path_m"), "b_skate_cm_s": row_b.get("skate_cm_s"),
        "b_agreement_pct": row_b.get("agreement_pct"), "root_path_diff_m": diff("root_path_m"),
        "skate_diff_cm_s": diff("skate_cm_s"), "agreement_diff_pct": diff("agreement_pct"),
    }


# ---- workers -----------------------------------------------------------------------------------

_MODELS: Dict[str, Tuple[Any, Path]] = {}  # sha256 -> (model, its file), per worker process


def _model(sha: str, path: Optional[Path] = None, data: Optional[bytes] = None) -> Tuple[Any, Path]:
    """The worker's model for bundle `sha`, loaded once (single-threaded) from its file or bytes."""
    if sha not in _MODELS:
        from .model import load_model
        if path is None:
            assert data is not None
            folder = Path(tempfile.mkdtemp(prefix="s2m-batch-bundle-"))
            path = folder / f"{sha[:16]}.s2m.npz"
            path.write_bytes(data)
        _MODELS[sha] = (load_model(path, threads=1), path)
    return _MODELS[sha]


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def _init_local_worker(bundles: Sequence[Tuple[str, str]]) -> None:
    # The parent decides on Ctrl-C (it reaches the whole process group); SIGTERM from the parent
    # unwinds the task so that its temporary files are removed.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _interrupt)
    os.environ["S2M_THREADS"] = "1"
    for sha, path in bundles:
        _model(sha, Path(path))


def _failure(e: BaseException) -> Dict[str, Any]:
    text = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    known = ("S2MError", "BridgeError", "WeightsError", "OSError", "ValueError")
    if type(e).__name__ not in known and not isinstance(e, (OSError, ValueError)):
        text = f"{type(e).__name__}: {text}"
    return {"status": "failed", "error": text}


def run_task(source: str, outputs: Sequence[str], options: Dict[str, Any],
             bundles: Sequence[Tuple[str, Optional[str], Optional[bytes]]]) -> Dict[str, Any]:
    """One recording with the first bundle (its outputs written) and, when a second is given, the
    second on the same noise (compared, not written). Never raises for a bad recording."""
    try:
        sha, path, data = bundles[0]
        model, file = _model(sha, Path(path) if path else None, data)
        row, motion = replay_recording(model, file, Path(source), [Path(p) for p in outputs], options)
        if len(bundles) > 1:
            sha_b, path_b, data_b = bundles[1]
            model_b, file_b = _model(sha_b, Path(path_b) if path_b else None, data_b)
            row_b, motion_b = replay_recording(model_b, file_b, Path(source), [], options)
            row["compare"] = compare_motions(motion, motion_b, row, row_b)
            row["time_s"] = round(row["time_s"] + row_b["time_s"], 3)
        return row
    except KeyboardInterrupt:
        raise
    except Exception as e:  # isolation: any failure of one recording is its row, the corpus goes on
        return _failure(e)


def run_remote_task(name: str, shown: str, recording: bytes, formats: Sequence[str], options: Dict[str, Any],
                    bundles: Sequence[Tuple[str, bytes]]) -> Dict[str, Any]:
    """run_task on a cluster worker: the recording comes as bytes, the output files go back as bytes."""
    folder = Path(tempfile.mkdtemp(prefix="s2m-batch-task-"))
    try:
        source = folder / name
        source.write_bytes(recording)
        outs = [folder / f"{source.stem}.{fmt}" for fmt in formats]
        row = run_task(str(source), [str(p) for p in outs], options, [(sha, None, data) for sha, data in bundles])
        if row.get("error"):
            row["error"] = row["error"].replace(str(source), shown)  # the path the user gave, not the worker's copy
        row["files"] = {p.name: p.read_bytes() for p in outs if p.is_file()} if row.get("status") == "ok" else {}
        return row
    finally:
        shutil.rmtree(folder, ignore_errors=True)


# ---- progress ----------------------------------------------------------------------------------

class CorpusProgress:
    """One line over the corpus on stderr: recordings and motion-seconds done, ETA (by input bytes)."""

    def __init__(self, tasks: int, total_bytes: int, stream: TextIO, enabled: bool = True) -> None:
        self.tasks, self.total_bytes = tasks, max(1, total_bytes)
        self.stream, self.enabled = stream, enabled
        self.tty = enabled and hasattr(stream, "isatty") and stream.isatty()
        self.t0 = time.monotonic()
        self._last = 0.0 if self.tty else self.t0
        self.done = self.failed = 0
        self.bytes = 0
        self.motion_s = 0.0
        self._drawn = False

    def line(self) -> str:
        elapsed = time.monotonic() - self.t0
        frac = self.bytes / self.total_bytes
        eta = elapsed * (1 - frac) / frac if frac > 0 else float("nan")
        eta_text = f"ETA {eta:.0f} s" if math.isfinite(eta) and self.done < self.tasks else \
            ("done" if self.done >= self.tasks else "ETA ?")
        failed = f", {self.failed} failed" if self.failed else ""
        return (f"s2m batch: {self.done}/{self.tasks} recordings{failed}, {self.motion_s:.1f} motion-s in "
                f"{elapsed:.1f} s ({self.motion_s / max(elapsed, 1e-9):.1f}x real time), {eta_text}")

    def update(self, size: int, motion_s: float, failed: bool) -> None:
        self.done += 1
        self.failed += int(failed)
        self.bytes += size
        self.motion_s += motion_s
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self._last < (0.1 if self.tty else 5.0) and self.done < self.tasks:
            return
        self._last = now
        if self.tty:
            self.stream.write("\r" + self.line() + " ")
            self._drawn = True
        else:
            self.stream.write(self.line() + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self._drawn:
            self.stream.write("\n")
            self.stream.flush()


# ---- the run -----------------------------------------------------------------------------------

@dataclass
class BatchConfig:
    outdir: Path
    model: Path
    options: Dict[str, Any]
    formats: List[str] = field(default_factory=lambda: ["npz"])
    jobs: int = 1
    scheduler: Optional[str] = None
    compare: Optional[Path] = None
    quiet: bool = False
    force: bool = False


def _key(sha: str, compare_sha: Optional[str], options: Dict[str, Any], formats: Sequence[str],
         source: Task) -> Dict[str, Any]:
    """What a finished recording's sidecar must match for it to be skipped."""
    st = source.source.stat() if source.source.exists() else None
    return {"model_sha256": sha, "compare_sha256": compare_sha, "options": options, "formats": list(formats),
            "input_size": st.st_size if st else None, "input_mtime_ns": st.st_mtime_ns if st else None}


def _done_before(cfg: BatchConfig, task: Task, key: Dict[str, Any]) -> Optional[Dict[str, Any]]:
    side = sidecar_path(cfg.outdir, task.rel)
    try:
        doc = json.loads(side.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(doc, dict) or doc.get("key") != json.loads(json.dumps(key)):
        return None
    if not all(p.is_file() for p in output_paths(cfg.outdir, task.rel, cfg.formats)):
        return None
    row = doc.get("row")
    return row if isinstance(row, dict) else None


def _remove_unfinished(outs: Sequence[Path], since_ns: int) -> None:
    """Outputs of a recording that did not finish: the temporary files atomic_file left beside
    `outs` (a worker stopped hard), and outputs a worker completed during this run that the
    summary cannot list (the run stopped before their row came back)."""
    for out in outs:
        with contextlib.suppress(OSError):
            if out.stat().st_mtime_ns >= since_ns:
                out.unlink()
        if out.parent.is_dir():
            for tmp in out.parent.glob(f".{out.name}.*.partial"):
                with contextlib.suppress(OSError):
                    tmp.unlink()


def run_batch(inputs: Sequence[str], cfg: BatchConfig, err: TextIO = sys.stderr) -> List[Dict[str, Any]]:
    """Every recording of `inputs` (module docstring); returns the summary rows (also written)."""
    cfg.outdir.mkdir(parents=True, exist_ok=True)
    tasks = find_recordings(inputs, cfg.outdir)
    sha = sha256_file(cfg.model)
    compare_sha = sha256_file(cfg.compare) if cfg.compare else None
    rows: Dict[int, Dict[str, Any]] = {}
    todo: List[int] = []
    keys: Dict[int, Dict[str, Any]] = {}
    for i, task in enumerate(tasks):
        keys[i] = _key(sha, compare_sha, cfg.options, cfg.formats, task)
        before = None if cfg.force else _done_before(cfg, task, keys[i])
        if before is not None:
            rows[i] = {**before, "status": "skipped"}
        else:
            todo.append(i)
    if len(todo) < len(tasks):
        print(f"s2m batch: {len(tasks) - len(todo)} of {len(tasks)} recordings already done with this bundle "
              "and these options: skipped", file=err)
    progress = CorpusProgress(len(todo), sum(tasks[i].size for i in todo), err, enabled=not cfg.quiet)
    interrupted = False
    started_ns = time.time_ns() - 1_000_000  # file systems with coarse time stamps round down

    def finish(i: int, row: Dict[str, Any]) -> None:
        task = tasks[i]
        files = row.pop("files", None)
        outs = output_paths(cfg.outdir, task.rel, cfg.formats)
        if files is not None and row.get("status") == "ok":
            for p in outs:
                if p.name in files:
                    p.parent.mkdir(parents=True, exist_ok=True)
                    with atomic_file(p, "wb", "output") as f:
                        f.write(files[p.name])
        row = {"recording": str(task.source), "model_sha256": sha, "options": cfg.options, **row}
        if compare_sha:
            row.setdefault("compare", {})["compare_sha256"] = compare_sha
        if row.get("status") == "ok":
            with atomic_file(sidecar_path(cfg.outdir, task.rel), "w", "sidecar") as f:
                json.dump({"key": keys[i], "row": row}, f, indent=1, sort_keys=True)
        rows[i] = row
        progress.update(task.size, float(row.get("duration_s") or 0.0), row.get("status") != "ok")

    previous = signal.signal(signal.SIGTERM, _interrupt) if _main_thread() else None
    try:
        if cfg.scheduler:
            _run_dask(cfg, tasks, todo, sha, compare_sha, finish)
        elif cfg.jobs > 1 and len(todo) > 1:
            _run_local(cfg, tasks, todo, sha, compare_sha, finish)
        else:
            bundles = [(sha, str(cfg.model), None)] + ([(compare_sha, str(cfg.compare), None)] if cfg.compare else [])
            for i in todo:
                outs = output_paths(cfg.outdir, tasks[i].rel, cfg.formats)
                outs[0].parent.mkdir(parents=True, exist_ok=True)
                finish(i, run_task(str(tasks[i].source), [str(p) for p in outs], cfg.options, bundles))
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        progress.close()
        for i in todo:
            if i not in rows:
                _remove_unfinished(output_paths(cfg.outdir, tasks[i].rel, cfg.formats), started_ns)
                rows[i] = {"recording": str(tasks[i].source), "status": "interrupted" if interrupted else "not run",
                           "model_sha256": sha, "options": cfg.options, "error": ""}
        ordered = [rows[i] for i in range(len(tasks))]
        write_summary(cfg.outdir, ordered, bool(compare_sha))
    if interrupted:
        raise KeyboardInterrupt
    return ordered


def _main_thread() -> bool:
    import threading
    return threading.current_thread() is threading.main_thread()


def _mp_context() -> Any:
    methods = multiprocessing.get_all_start_methods()
    if "forkserver" not in methods:
        return multiprocessing.get_context("spawn")
    ctx = multiprocessing.get_context("forkserver")
    # the server imports the runtime once; each worker forked from it starts without re-importing
    ctx.set_forkserver_preload(["s2m_embedded.batch", "s2m_embedded.model", "s2m_embedded.replay",
                                "s2m_embedded.contact", "firmware_bridge.gait_report"])
    return ctx


def _run_local(cfg: BatchConfig, tasks: List[Task], todo: List[int], sha: str, compare_sha: Optional[str],
               finish: Callable[[int, Dict[str, Any]], None]) -> None:
    init = [(sha, str(cfg.model.resolve()))] + ([(compare_sha, str(cfg.compare.resolve()))] if cfg.compare else [])
    bundles = [(s, p, None) for s, p in init]
    ex = cf.ProcessPoolExecutor(max_workers=min(cfg.jobs, len(todo)), mp_context=_mp_context(),
                                initializer=_init_local_worker, initargs=(init,))
    try:
        pending: Dict[cf.Future, int] = {}
        queue = iter(todo)
        for i in _take(queue, 2 * cfg.jobs):
            pending[_submit_local(ex, cfg, tasks[i], bundles)] = i
        while pending:
            done, _ = cf.wait(pending, return_when=cf.FIRST_COMPLETED)
            for fut in done:
                i = pending.pop(fut)
                try:
                    row = fut.result()
                except cf.process.BrokenProcessPool as e:
                    raise S2MError(f"a worker process died ({e}); rerun to resume") from None
                finish(i, row)
                for j in _take(queue, 1):
                    pending[_submit_local(ex, cfg, tasks[j], bundles)] = j
        ex.shutdown(wait=True)
    except BaseException:
        # The pool has no way to stop running tasks: its processes get SIGTERM, which unwinds them.
        procs = list((getattr(ex, "_processes", None) or {}).values())
        ex.shutdown(wait=False, cancel_futures=True)
        for p in procs:
            with contextlib.suppress(Exception):
                p.terminate()
        for p in procs:
            with contextlib.suppress(Exception):
                p.join(10)
        raise


def _take(it: Iterator[int], n: int) -> List[int]:
    out = []
    for _ in range(n):
        try:
            out.append(next(it))
        except StopIteration:
            break
    return out


def _submit_local(ex: cf.ProcessPoolExecutor, cfg: BatchConfig, task: Task, bundles: list) -> cf.Future:
    outs = output_paths(cfg.outdir, task.rel, cfg.formats)
    outs[0].parent.mkdir(parents=True, exist_ok=True)
    return ex.submit(run_task, str(task.source.resolve()), [str(p.resolve()) for p in outs], cfg.options, bundles)


def _run_dask(cfg: BatchConfig, tasks: List[Task], todo: List[int], sha: str, compare_sha: Optional[str],
              finish: Callable[[int, Dict[str, Any]], None]) -> None:
    try:
        from dask.distributed import Client, as_completed
    except ImportError:
        raise S2MError("--scheduler needs dask.distributed: pip install 's2m-embedded[cluster]' "
                       "(or pip install 'dask[distributed]')") from None
    try:
        client = Client(cfg.scheduler, timeout=30)
    except OSError as e:
        raise S2MError(f"--scheduler {cfg.scheduler}: cannot reach the Dask scheduler ({e}); start it with "
                       "`dask scheduler` and workers with `dask worker ADDRESS`") from None
    futures: Dict[Any, int] = {}
    try:
        workers = max(1, len(client.scheduler_info().get("workers", {})))
        # The bundle goes to every worker once; tasks carry a reference to it, not its bytes.
        shipped = [(sha, client.scatter(cfg.model.read_bytes(), broadcast=True, hash=False))]
        if cfg.compare and compare_sha:
            shipped.append((compare_sha, client.scatter(cfg.compare.read_bytes(), broadcast=True, hash=False)))
        queue = iter(todo)

        def submit(i: int) -> Any:
            task = tasks[i]
            try:
                data = task.source.read_bytes()
            except OSError as e:
                data = b""
                finish(i, {"status": "failed", "error": f"{task.source}: {e.strerror}"})
                return None
            fut = client.submit(run_remote_task, task.source.name, str(task.source), data, cfg.formats, cfg.options,
                                shipped, pure=False)
            futures[fut] = i
            return fut

        ac = as_completed([f for f in (submit(i) for i in _take(queue, 2 * workers)) if f is not None])
        for fut in ac:
            i = futures.pop(fut)
            try:
                row = fut.result()
            except Exception as e:  # a worker lost mid-task: that recording's row, the rest go on
                row = _failure(e)
            finish(i, row)
            for j in _take(queue, 1):
                nxt = submit(j)
                if nxt is not None:
                    ac.add(nxt)
    finally:
        with contextlib.suppress(Exception):
            client.cancel(list(futures))
        with contextlib.suppress(Exception):
            client.close()


# ---- summary -----------------------------------------------------------------------------------

def _csv_value(v: Any) -> Any:
    if isinstance(v, (dict, list)):
        return json.dumps(v, sort_keys=True)
    return "" if v is None else v


def write_summary(outdir: Path, rows: List[Dict[str, Any]], compare: bool) -> Tuple[Path, Path]:
    """summary.json (everything) and summary.csv (one line per recording), both atomically."""
    doc = {"version": __version__, "recordings": rows,
           "totals": {"recordings": len(rows), **{s: sum(r.get("status") == s for r in rows)
                                                  for s in ("ok", "skipped", "failed", "interrupted")},
                      "motion_s": round(sum(float(r.get("duration_s") or 0) for r in rows
                                            if r.get("status") in ("ok", "skipped")), 3)}}
    jpath, cpath = outdir / "summary.json", outdir / "summary.csv"
    with atomic_file(jpath, "w", "summary") as f:
        json.dump(doc, f, indent=1, sort_keys=True, allow_nan=False)
    fields = list(SUMMARY_FIELDS) + (list(COMPARE_FIELDS) if compare else [])
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        flat = {**r, **(r.get("compare") or {})}
        w.writerow({k: _csv_value(flat.get(k)) for k in fields})
    with atomic_file(cpath, "w", "summary") as f:
        f.write(buf.getvalue())
    return jpath, cpath


def _fmt(x: Any, spec: str) -> str:
    width = spec.split(".")[0]
    return "-".rjust(int(width) if width.isdigit() else 0) if x is None else format(x, spec)


def print_table(rows: List[Dict[str, Any]], compare: bool, out: TextIO = sys.stdout) -> None:
    """Per recording: status, duration, time, skate, agreement, root path vs insoles' distance."""
    print(f"{'recording':<32} {'status':<11} {'dur s':>7} {'time s':>7} {'skate':>6} {'agree%':>6} "
          f"{'root m':>7} {'insole m':>8}  error", file=out)
    for r in rows:
        name = Path(r["recording"]).name[-32:]
        print(f"{name:<32} {r.get('status', ''):<11} {_fmt(r.get('duration_s'), '7.1f')} "
              f"{_fmt(r.get('time_s'), '7.1f')} {_fmt(r.get('skate_cm_s'), '6.2f')} "
              f"{_fmt(r.get('agreement_pct'), '6.1f')} {_fmt(r.get('root_path_m'), '7.2f')} "
              f"{_fmt(r.get('insoles_distance_m'), '8.2f')}  {r.get('error') or ''}", file=out)
    if not compare:
        return
    print("\nbundle B - bundle A, same recording, same noise:", file=out)
    print(f"{'recording':<32} {'joints mean cm':>14} {'max cm':>8} {'root end cm':>11} {'d path m':>8} "
          f"{'d skate':>8} {'d agree%':>8}", file=out)
    for r in rows:
        c = r.get("compare") or {}
        if "joints_mean_cm" not in c:
            continue
        print(f"{Path(r['recording']).name[-32:]:<32} {_fmt(c.get('joints_mean_cm'), '14.2f')} "
              f"{_fmt(c.get('joints_max_cm'), '8.2f')} {_fmt(c.get('root_end_cm'), '11.2f')} "
              f"{_fmt(c.get('root_path_diff_m'), '8.2f')} {_fmt(c.get('skate_diff_cm_s'), '8.2f')} "
              f"{_fmt(c.get('agreement_diff_pct'), '8.1f')}", file=out)
