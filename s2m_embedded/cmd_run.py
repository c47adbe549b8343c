"""`s2m run`: live reconstruction from insoles into a shared-memory ring and files.

    s2m run --model BUNDLE --source SPEC [--steps N] [--ring poses] [--record session.txt]
            [-o session.npz -o session.bvh]
    s2m run --port /dev/ttyACM0 [--port-right URL] ...       (serial, the same as --source PORT)

SPEC names the input (firmware_bridge.sources): a serial device or pyserial URL, `i2c:LEFT,RIGHT`
for DIY insoles on two I2C buses, `udp://` or `tcp://` for a network stream.

The session's threads are in live_session.py, the step lowering when it falls behind in live.py
(the first pose after a change is flagged outputs.FLAG_STEPS_CHANGED), the status line in
status.py; this module reads the options, builds the pieces, runs them and prints the summary.

Stopping. SIGINT or SIGTERM (or --duration, or --idle-exit after the input went quiet): the input
is closed, the samples already received become frames, the window being computed finishes, at
most one more window's worth of the frames received is reconstructed (all of them unless the
session was behind; the rest stay in the --record file) and the session end is flushed (the
clip-end window), then the ring is closed (readers see the end of the stream) and the files are
finalised (npz, bvh, jsonl; the --record file). Exit status 0. A second signal aborts at once
(status 130) and leaves only `*.partial` files. `s2m replay RECORD_FILE` later gives the same
frames and, unless the steps were lowered or frames were left out at the stop, the same poses
(it takes the model, steps, sampler, seed and gain from the recording's header).
"""
from __future__ import annotations

import argparse
import math
import queue
import signal
import sys
import threading
import time
from datetime import datetime
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np

from firmware_bridge.frames import FramePipeline
from firmware_bridge.imu_frame import DEFAULT_CALIBRATION_S, DEFAULT_GAIN
from firmware_bridge.resample import MAX_CLOCK_GAP_S
from firmware_bridge.sources import SampleSource, SourceOptions, check_source, open_source, source_kind

from . import __version__, blas, network
from .cli_args import (
    add_gain_argument,
    add_model_arguments,
    add_output_arguments,
    check_gain,
    check_output_args,
    check_threads_arg,
    model_path,
    resolve_sampling,
)
from .errors import S2MError
from .live import AdaptiveReconstructor, StepGovernor, choose_setting, measure_window_s, window_time_model
from .live_ins import LiveIns
from .live_session import InputThread, Publisher, run_session
from .model import load_model
from .outputs import StreamingOutputs
from .ring import PoseWriter
from .sequence import FPS, Reconstructor
from .session_file import SessionRecorder
from .sinks import PoseSink, RingSink, StreamingFiles, abort_all, close_all
from .status import Counters, Printer, StatusThread


def add_arguments(parser: argparse.ArgumentParser) -> None:
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--source", metavar="SPEC",
                       help="where the samples come from: /dev/ttyACM0 or a pyserial URL (serial), "
                       "i2c:/dev/i2c-1,/dev/i2c-3 (DIY insoles: left, right bus), udp://HOST:PORT, tcp://HOST:PORT")
    where.add_argument("--port", metavar="URL",
                       help="serial device of the insoles (/dev/ttyACM0) or a pyserial URL (socket://host:port)")
    parser.add_argument("--port-right", metavar="URL",
                        help="a second port for the right insole (then --port is the left one)")
    parser.add_argument("--clock", choices=("device", "host"),
                        help="sample timestamps: device clock (default with one port) or host clock "
                        "(default with two ports: independent devices)")
    parser.add_argument("--baud", type=int, default=460_800, help="baud rate (default 460800)")
    parser.add_argument("--columns", metavar="FILE",
                        help="network sources: the column map of the stream's records (firmware_bridge/MOTICON.md)")
    parser.add_argument("--record", metavar="FILE",
                        help="record the raw input to FILE (replayable by s2m replay and s2m simulate)")
    parser.add_argument("--min-steps", type=int, default=1, metavar="N",
                        help="never lower the sampler steps below N when falling behind (default 1; "
                        "= --steps keeps them fixed)")
    parser.add_argument("--catch-up", choices=("on", "off"), default="on",
                        help="on (default): when windows fall behind, the next one emits every frame waiting (up "
                        "to half a window) instead of its hop, so a slow window leaves no backlog; off: windows "
                        "always --hop apart, so the poses are those of s2m replay of the same frames")
    parser.add_argument("--latency", type=float, metavar="SECONDS",
                        help="target mean frame-to-pose latency: picks --hop and --steps (those not given) that meet "
                        "it on this machine from a short measurement at start-up, and lets the step governor keep "
                        "it (the status line's latency; the choice is printed)")
    parser.add_argument("--duration", type=float, metavar="SECONDS", help="stop after SECONDS")
    parser.add_argument("--idle-exit", type=float, metavar="SECONDS",
                        help="stop when no sample arrived for SECONDS (e.g. a finished simulation)")
    parser.add_argument("--wait-for-port", action="store_true",
                        help="start even if the device is not there yet or a socket:// port does not answer "
                        "(report it, retry with backoff)")
    parser.add_argument("--discard", action="store_true",
                        help="run without any output (-o, --ring, --record), for the status line only")
    add_model_arguments(parser)
    add_output_arguments(parser)
    add_gain_argument(parser)
    network.add_arguments(parser)


def _source_spec(args: argparse.Namespace) -> str:
    spec = args.source if args.source is not None else args.port
    if args.port_right and source_kind(spec) != "serial":
        raise S2MError(f"--port-right: only for serial ports; {spec} is not one")
    return spec


def _source_options(args: argparse.Namespace) -> SourceOptions:
    return SourceOptions(clock=args.clock, baudrate=args.baud, right=args.port_right, wait=args.wait_for_port,
                         columns=args.columns)


WARM_UP_STEPS = 8  # the core chooser measures both core counts within its first 7 calls of a kind


def _warm_up(model: Any, hop: int, seam: int) -> None:
    """Two throwaway windows before the port opens, a first one and one `hop` later, of
    WARM_UP_STEPS steps: the live windows then run at their own speed instead of also paying for
    first-use costs (buffers of each shape, worker start-up, the core chooser's first measurements
    of both core counts), which the step governor would take for a slow machine."""
    W = model.window
    frames = np.broadcast_to(model.normalizer.insoles_mean.astype(np.float32), (W + hop, 50))
    steps = min(WARM_UP_STEPS, model.diffusion_steps)
    Reconstructor(model, steps=steps, hop=hop, seam=seam).push(np.ascontiguousarray(frames))


def _choose_for_latency(args: argparse.Namespace, model: Any, given: Dict[str, Optional[int]],
                        printer: Printer) -> None:
    """--latency: time a few windows, then set args.hop and args.steps (those not given; the
    recommended steps are the most it will use) and say what was chosen."""
    top = args.steps
    points = sorted({max(1, min(2, top)), max(1, min(8, top))})
    measured = measure_window_s(model, points)
    choice = choose_setting(window_time_model(measured), args.latency, model.window, top, args.min_steps,
                            hop=given["hop"], steps=given["steps"])
    args.hop, args.steps = choice.hop, choice.steps
    timing = ", ".join(f"{t:.3f} s at {s} steps" for s, t in sorted(measured.items()))
    expect = (f"hop {choice.hop}, {choice.steps} steps: a window in ~{choice.window_s:.3f} s, latency "
              f"~{choice.mean_latency_s:.3f} s mean, ~{choice.max_latency_s:.3f} s max")
    if choice.met:
        printer(f"latency target {args.latency:g} s: one window takes {timing} here; {expect}")
    else:
        printer(f"latency target {args.latency:g} s cannot be met here (one window takes {timing}); closest: "
                f"{expect}")


def _check_args(args: argparse.Namespace) -> None:
    for name in ("duration", "idle_exit", "latency"):
        value = getattr(args, name)
        if value is not None and not (math.isfinite(value) and value > 0):
            raise S2MError(f"--{name.replace('_', '-')} {value}: give a positive number of seconds")
    check_threads_arg(args)
    if args.min_steps < 1:
        raise S2MError(f"--min-steps {args.min_steps}: give at least 1")
    check_gain(args)
    network.check_args(args)
    if args.record is not None:
        record = Path(args.record)
        if not (record.parent if str(record.parent) else Path(".")).is_dir():
            raise S2MError(f"--record {record}: folder {record.parent} does not exist; create it first")
        if any(record.resolve() == Path(o).resolve() for o in args.output):
            raise S2MError(f"--record {record}: also given as -o; choose another name")


def _meta(args: argparse.Namespace, spec: str, model_file: Path, steps: int, clock: str,
          gain: float, calibration_s: float, max_gap_s: float) -> Dict[str, str]:
    meta = {"Recorded by": f"s2m run {__version__}", "Start time": datetime.now().astimezone().isoformat(),
            "Source": spec, "Clock": clock, "Gain": repr(gain), "Calibration": repr(calibration_s),
            "Max gap": repr(max_gap_s),
            "Model": str(model_file), "Steps": str(steps),
            "Sampler": args.sampler, "Seed": str(args.seed), "Guidance": repr(args.w), "Hop": str(args.hop),
            "Seam-blend": str(args.seam_blend)}
    if source_kind(spec) == "serial":
        meta["Port"] = spec
    if args.port_right:
        meta["Port right"] = args.port_right
    return meta


def run(args: argparse.Namespace) -> int:
    _check_args(args)
    outputs_paths = check_output_args(args)
    if not (outputs_paths or args.ring or args.record or args.discard):
        raise S2MError("no -o, --ring or --record given: the poses would be discarded; name an output "
                       "(e.g. -o session.npz, --ring poses) or pass --discard to run for the status line only")
    spec = _source_spec(args)
    check_source(spec, _source_options(args))
    model_file = model_path(args.model)
    if blas.warning():
        print(blas.warning(), file=sys.stderr, flush=True)
    model = load_model(model_file, threads=args.threads)
    given = {"hop": args.hop, "steps": args.steps}
    resolve_sampling(args, model)
    printer = Printer(sys.stderr)
    if args.latency is not None:
        _choose_for_latency(args, model, given, printer)
    _warm_up(model, args.hop, args.seam_blend)
    gain = DEFAULT_GAIN if args.gain is None else args.gain
    calibration_s = DEFAULT_CALIBRATION_S if args.calibration is None else args.calibration
    max_gap_s = MAX_CLOCK_GAP_S if args.max_gap is None else args.max_gap
    clock = args.clock or ("host" if args.port_right or source_kind(spec) == "i2c" else "device")
    recon = AdaptiveReconstructor(model, steps=args.steps, sampler=args.sampler, w=args.w, seed=args.seed,
                                  vertical_th=args.vertical_th, hop=args.hop, catch_up=args.catch_up == "on",
                                  seam=args.seam_blend)
    governor = StepGovernor(recon.steps, args.min_steps)
    config: Dict[str, Any] = {
        "command": "s2m run", "version": __version__, "source": spec, "port_right": args.port_right,
        "clock": clock, "record": args.record, "model": str(model_file), "model_name": model.config.get("name"),
        "normalizer_id": model.normalizer.id, "window": model.window, "diffusion_T": model.diffusion_steps,
        "steps": recon.steps, "sampler": args.sampler, "w": args.w, "seed": args.seed,
        "hop": recon.hop, "seam_blend": recon.seam, "catch_up": recon.catch_up, "latency_target_s": args.latency,
        "vertical_th": bool(args.vertical_th), "gain": gain,
        "calibration_s": calibration_s, "fps": FPS,
        "max_gap_s": max_gap_s, "source_kind": "live",
        # live, the INS guides the root from the strides seen so far (live_ins.py)
        "contact": args.contact,
    }
    counters = Counters(steps=recon.steps, window=model.window)
    stop = threading.Event()
    signalled: List[str] = []

    def on_signal(signum: int, frame: object) -> None:
        if stop.is_set() and signalled:
            raise KeyboardInterrupt  # second signal: abort now
        signalled.append(signal.Signals(signum).name)
        stop.set()

    ring: Optional[RingSink] = None
    sinks: List[PoseSink] = []
    outputs: Optional[StreamingOutputs] = None
    recorder: Optional[SessionRecorder] = None
    source: Optional[SampleSource] = None
    reader: Optional[InputThread] = None
    net: Optional[network.NetworkOutputs] = None
    finished = False
    status_done = threading.Event()
    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        ring_name = network.ring_name(args)
        if network.wanted(args):
            net = network.NetworkOutputs(args, pace=1.0, report=printer)
            sinks += net.before_ring
        if ring_name:
            ring = RingSink(PoseWriter(ring_name, args.ring_capacity, fps=FPS))
            sinks.append(ring)
            if net is not None:
                net.start_view(ring.name, f"s2m run {spec}")
        if outputs_paths:
            outputs = StreamingOutputs(outputs_paths, fps=FPS, config=config, skeleton=args.skeleton,
                                       report=lambda line: printer(f"error: {line}"))
            sinks.append(StreamingFiles(outputs))
        if net is not None:
            sinks += net.after_ring
        recorder = SessionRecorder(args.record, _meta(args, spec, model_file, recon.steps, clock, gain,
                                                      calibration_s, max_gap_s),
                                   report=lambda line: printer(f"error: {line}")) if args.record else None
        options = _source_options(args)
        options.clock = clock
        source = open_source(spec, options)
        frames: queue.Queue[Any] = queue.Queue()
        live_ins = LiveIns() if args.contact == "ins" else None
        reader = InputThread(source, FramePipeline(gain, calibration_s, max_gap_s), recorder, frames, stop,
                             counters, args.idle_exit, ins=live_ins)
        status = StatusThread(counters, source, printer, status_done)
        status.extra = net.status if net is not None else None
        publisher = Publisher(sinks, counters, contact=args.contact != "off", ins=live_ins)
        inputs = spec + (f" + {args.port_right}" if args.port_right else "")
        printer(f"{inputs} -> {model_file.name} (W {model.window}, hop {recon.hop}, {recon.steps} steps "
                f"{args.sampler})"
                + (f" -> ring {ring.name!r}" if ring else "") + "; Ctrl-C to stop")
        for url, problem in (source.port_problems() if hasattr(source, "port_problems") else []):
            printer(f"waiting for {url}: {problem}; retrying (every 2 s at most)")
        reader.start()
        status.start()
        t_start = time.monotonic()
        run_session(recon, governor, frames, publisher, counters, printer, stop, args.duration, t_start,
                    latency=args.latency)
        reader.join()
        if recon.received >= model.window:
            last = recon.flush()
            publisher.publish(last)
            counters.windows += bool(len(last))
        else:
            printer(f"session ended after {recon.received} frames, fewer than one window ({model.window}): "
                    "no poses")
        status_done.set()
        status.join()
        config["step_changes"] = [list(c) for c in recon.changes]
        config["caught_up_windows"] = recon.caught_up  # a replay repeats the poses up to the first of them
        config["frames"] = publisher.published
        written = close_all(sinks)  # the ring first: its readers see the end while the files are written
        if net is not None:
            net.close()
        finished = True
        _summary(printer, signalled, reader, source, counters, recon, publisher, written, recorder, ring,
                 time.monotonic() - t_start, args.duration)
        if reader.error is not None:
            e = reader.error
            raise S2MError(f"input stopped: {e}") if not isinstance(e, S2MError) else e
        failures = dict(outputs.failed) if outputs is not None else {}
        if recorder is not None and recorder.failed is not None:
            failures[recorder.partial] = recorder.failed
        for path, reason in failures.items():
            printer(f"error: {path} failed ({reason}); the other outputs are complete")
        return 1 if failures else 0
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        status_done.set()
        if not finished:
            stop.set()
            if source is not None:
                source.close()
            if reader is not None and reader.is_alive():
                reader.join(timeout=5.0)  # it owns the recorder until it ends
            abort_all(sinks)
            if net is not None:
                net.abort()
            if recorder is not None:
                recorder.abort()


def _summary(printer: Printer, signalled: List[str], reader: InputThread, source: Any, counters: Counters,
             recon: AdaptiveReconstructor, publisher: Publisher, written: List[Path],
             recorder: Optional[SessionRecorder], ring: Optional[RingSink], wall_s: float,
             duration: Optional[float] = None) -> None:
    if signalled:
        why = signalled[0]
    elif reader.error is not None:
        why = "input error, below"
    elif reader.ended_idle:
        why = "input idle"
    elif duration is not None and wall_s >= duration:
        why = f"--duration {duration:g} s reached"
    else:
        why = "input ended"
    stats = source.stats()
    steps = " -> ".join([str(c[1]) for c in recon.changes] + [str(recon.steps)])
    printer(f"stopped ({why}) after {wall_s:.1f} s: {counters.samples} samples, {counters.frames} frames, "
            f"{publisher.published} poses ({publisher.published / FPS:.1f} s), {counters.windows} windows, "
            f"steps {steps}, drops {stats.drops + stats.overflows}, refused {counters.refused}")
    if counters.latency_n:
        printer(f"frame-to-pose latency {counters.latency_sum / counters.latency_n:.3f} s mean, "
                f"{counters.latency_max:.3f} s max over {counters.latency_n} poses (hop {recon.hop}; "
                f"the first window's {counters.window} frames left out)")
    if recon.caught_up:
        printer(f"caught up: {recon.caught_up} of {counters.windows} windows emitted more than the hop of "
                f"{recon.hop} frames (all that were waiting) after falling behind")
    note = stats.note() if hasattr(stats, "note") else ""  # a network source's bad-input and pace counts
    if note:
        where = source.ports[0] if getattr(source, "ports", None) else "input"
        printer(f"{where}: {note}" + (" (no bad input reached the model)" if "bad input" in note else ""))
    if counters.unreconstructed:
        printer(f"stopping while behind: the last {counters.unreconstructed} frames were not reconstructed "
                "(they are in the --record file, if any)")
    if written:
        printer(f"wrote {', '.join(str(p) for p in written)}")
    if recorder is not None and recorder.failed is None:
        printer(f"recorded {recorder.samples} samples to {recorder.path}")
    elif recorder is not None:
        printer(f"recording failed ({recorder.failed}): {recorder.partial} holds {recorder.held()} samples")
    if ring is not None:
        printer(f"ring {ring.name!r} closed after {publisher.published} poses")
