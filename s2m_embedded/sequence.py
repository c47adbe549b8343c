"""Whole-sequence reconstruction: insole frames [F, 50] -> poses [F, 22, 3] (docs/authors-model.md §5).

Windows of W frames follow each other by a hop of h frames (1 <= h <= W/2; the authors' h = W/2 is
the default). Window i's first W - h frames are inpainted, at every noise level t, with window
i-1's last W - h frames at that same level (after window i-1's own inpainting); the first window
contributes all W frames, every later window its last h. A smaller hop emits poses sooner after
their insole frames (live latency) for more windows per second of input.

The clip end. When F - W is not a multiple of h, the authors shift the last window to
[F - W, F) but still inpaint and emit it as if it were a regular one, so their output is longer
than the input and its tail misaligned. Here the shifted last window is inpainted on its whole
real overlap with the previous window (ov = W - r frames, r the frames not yet emitted) and
emits exactly those r frames: always exactly F frames, aligned. Where F - W is a multiple of
h this is the authors' loop exactly. F < W is refused (no padding policy guesses motion).

Offline, all windows advance together: at level t, window i's inpainted part is window i-1's
x_t, whatever the hop, so B windows are one batched network call per step (chunks of `batch`
windows bound the memory; the previous chunk's last window carries its trajectory to the next).
`Reconstructor` runs the same windows one at a time as frames arrive.

Catching up. A live session that falls behind holds more than one hop of frames when its next
window is due. With `catch_up` the next window then emits all of them (at most W/2: the window
still inpaints its first W - n frames from the one before, as a window of hop n would), so one
slow window costs one window's delay instead of a backlog that drains at the rate the machine is
faster than real time. The poses then differ from `reconstruct` with the fixed hop from that
window on (they are those of a window of the larger hop); a session whose windows never have
more than their hop of frames waiting gets exactly the fixed hop's poses.

Segments. A clock gap in the input (no insole sample for longer than --max-gap: the frames skip
the time between, the first after it flagged FLAG_INPUT_GAP) ends a segment, and reconstruction
starts afresh after it, exactly as at the start of a clip: `Reconstructor.new_segment()` finishes
the segment before (its clip-end window) and the next window is a first window again (nothing
inpainted from before the gap, window numbers and so the seeded noise start again at 0, the root
again at the origin). A segment therefore gets the same poses as the same frames reconstructed
alone. A segment shorter than a window (W frames) is reconstructed as one window whose missing
frames hold its last frame (its own poses only are kept): the only case where frames are made up,
and those are never output. `segment_starts` finds the segments in a frame table's flags.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from .errors import S2MError
from .model import Condition, Model
from .noise import NoiseSource, SeededNoise
from .parallel import Broken
from .scheduler import make_scheduler
from .seams import SEAM_ROWS, blend_seam

F32 = np.float32
FPS = 30.0
VERTICAL_TH = 5.0  # normalized |d_y| below this is set to 0 with vertical_th (authors' option)
MAX_SEAM = 50  # frames: at most half the authors' window


@dataclass
class Motion:
    """Reconstructed poses. Frames `start`..`start + len - 1` of the session."""

    global_joints: np.ndarray  # [F, 22, 3] metres, Y up; joint 0 is the root
    root: np.ndarray  # [F, 3] root position: cumulative sum of displacements from the origin
    relative_joints: np.ndarray  # [F, 21, 3] joints 1..21 relative to the root, world orientation
    poses_normalized: np.ndarray  # [F, 66] model units: displacement [0:3], joints [3:66]
    fps: float = FPS
    start: int = 0
    info: Dict[str, Any] = field(default_factory=dict)
    # Set by the contact stage (contact.py): per frame the insoles' contact state, uint8 0/1 columns
    # L heel, L toe, R heel, R toe [F, 4], and the stage's lock weight per foot (L, R) [F, 2], 0..1.
    contact: Optional[np.ndarray] = None
    lock: Optional[np.ndarray] = None

    def __len__(self) -> int:
        return len(self.root)

    @staticmethod
    def empty(start: int = 0, fps: float = FPS) -> Motion:
        """No poses, placed at session frame `start`."""
        e = np.empty
        return Motion(e((0, 22, 3), F32), e((0, 3), F32), e((0, 21, 3), F32), e((0, 66), F32), fps=fps, start=start)

    def frames(self, a: int, b: Optional[int] = None) -> Motion:
        """Poses a..b-1 (counted from this motion's first), keeping their session frame numbers."""
        extra = {k: getattr(self, k)[a:b] for k in ("contact", "lock") if getattr(self, k) is not None}
        return Motion(self.global_joints[a:b], self.root[a:b], self.relative_joints[a:b], self.poses_normalized[a:b],
                      fps=self.fps, start=self.start + a, **extra)

    def shifted(self, offset: Optional[np.ndarray] = None, start: Optional[int] = None) -> Motion:
        """The same poses moved by `offset` [3] (metres, world frame) and/or numbered from `start`."""
        off = np.zeros(3, F32) if offset is None else np.asarray(offset, F32)
        return Motion(self.global_joints + off, self.root + off, self.relative_joints, self.poses_normalized,
                      fps=self.fps, start=self.start if start is None else start, contact=self.contact,
                      lock=self.lock)

    @staticmethod
    def concat(parts: Sequence[Motion]) -> Motion:
        parts = [p for p in parts if len(p)]
        if not parts:
            raise S2MError("no frames to concatenate")
        extra = {k: np.concatenate([getattr(p, k) for p in parts]) for k in ("contact", "lock")
                 if all(getattr(p, k) is not None for p in parts)}
        return Motion(*(np.concatenate([getattr(p, k) for p in parts]) for k in
                        ("global_joints", "root", "relative_joints", "poses_normalized")),
                      fps=parts[0].fps, start=parts[0].start, **extra)


class NonFiniteOutput(S2MError):
    """A window's poses came out NaN or Inf (a model that overflows on this input): the session stops."""


def check_window_output(motion: Motion, window: int) -> None:
    """Refuse a window whose poses are not all finite, naming the window and its frames."""
    for name in ("global_joints", "root", "poses_normalized"):
        a = getattr(motion, name)
        if not np.isfinite(a).all():
            bad = int(np.argwhere(~np.isfinite(a.reshape(len(a), -1)))[0][0])
            raise NonFiniteOutput(
                f"window {window} (frames {motion.start}-{motion.start + len(motion) - 1}) came out NaN or Inf "
                f"at frame {motion.start + bad} ({name}): the model overflows on this input (weights or normalizer "
                "out of range?); stopped, no output was completed")


@dataclass(frozen=True)
class WindowPlan:
    """One window: its first frame, how many leading frames are inpainted from the previous
    window's last `overlap` frames, and which of its frames it contributes to the output."""

    index: int
    start: int
    overlap: int

    @property
    def emit_from(self) -> int:
        return self.overlap


def segment_starts(flags: np.ndarray) -> List[int]:
    """The frames after a clock gap (flag FLAG_INPUT_GAP, bit 9 of the pose flags), each the first of
    a new segment (frame 0 is not listed)."""
    from firmware_bridge.resample import FLAG_INPUT_GAP

    return [int(k) for k in np.nonzero(np.asarray(flags, np.uint32) & FLAG_INPUT_GAP)[0] if k > 0]


def segment_windows(F: int, W: int, hop: Optional[int], starts: Sequence[int] = ()) -> int:
    """How many windows reconstruct F frames cut into segments at `starts` (a short segment is one)."""
    edges = [0, *sorted(k for k in set(starts) if 0 < k < F), F]
    return sum(len(plan_windows(b - a, W, hop)) if b - a >= W else 1 for a, b in zip(edges[:-1], edges[1:]))


def check_hop(hop: Optional[int], W: int) -> int:
    """The hop for a window of W frames: `hop`, or W/2 when None; 1..W/2 or an S2MError."""
    if hop is None:
        return W // 2
    if not 1 <= int(hop) <= W // 2:
        raise S2MError(f"hop {hop}: this model's window is {W} frames; give a hop of 1..{W // 2} frames "
                       f"(W/2 = {W // 2} is the authors')")
    return int(hop)


def check_seam(seam: int) -> int:
    """Frames over which a window seam is blended (seams.py): 0 (off) .. MAX_SEAM, or an S2MError."""
    if not 0 <= int(seam) <= MAX_SEAM:
        raise S2MError(f"seam blend of {seam} frames: give 0 (off, the authors' windows) to {MAX_SEAM} frames")
    return int(seam)


def plan_windows(F: int, W: int, hop: Optional[int] = None) -> List[WindowPlan]:
    """The windows covering F frames (F >= W), in order; consecutive ones `hop` frames apart (default W/2)."""
    hop = check_hop(hop, W)
    if F < W:
        raise S2MError(
            f"insole sequence has {F} frames; the model needs at least one window of {W} frames "
            f"({W / FPS:.2f} s at 30 Hz): record longer"
        )
    plans = [WindowPlan(0, 0, 0)]
    end = W
    while end < F:
        if end + hop <= F:
            plans.append(WindowPlan(len(plans), end + hop - W, W - hop))
            end += hop
        else:  # the last window, aligned to the clip end, overlapping the previous by W - r
            r = F - end
            plans.append(WindowPlan(len(plans), F - W, W - r))
            end = F
    return plans


class Trajectory:
    """A window's x at every level of its chain, after inpainting: [S, W, 63], filled step by
    step. The next window inpaints from it; `get(k)` waits until level k is in, so the next
    window's chain can run in another thread one step behind this one."""

    def __init__(self, steps: int, W: int) -> None:
        self.x = np.empty((steps, W, 63), F32)
        self._filled = 0
        self._failed = False
        self._cv = threading.Condition()

    def put(self, k: int, x: np.ndarray) -> None:
        self.x[k] = x
        with self._cv:
            self._filled = k + 1
            self._cv.notify_all()

    def get(self, k: int) -> np.ndarray:
        if self._filled <= k:
            with self._cv:
                while self._filled <= k and not self._failed:
                    self._cv.wait()
            if self._failed:
                raise Broken("the previous window's chain failed")  # its own error is the one reported
        return self.x[k]

    def fail(self) -> None:
        with self._cv:
            self._failed = True
            self._cv.notify_all()


class _Sampler:
    """Runs the diffusion chain of a batch of consecutive windows, inpainting as it goes."""

    def __init__(self, model: Model, steps: Optional[int], sampler: str, w: float,
                 noise: NoiseSource, before: int = 0) -> None:
        self.model, self.w, self.noise = model, float(w), noise
        self.before = before  # inpainted rows just before each window's emitted ones also predicted (seams.py)
        self.sched = make_scheduler(sampler, model.diffusion_steps, steps)
        self.steps = len(self.sched.timesteps)

    def run(self, plans: Sequence[WindowPlan], c_norm: np.ndarray, carry: Optional[Trajectory],
            traj: Optional[Trajectory] = None, threads: Optional[int] = None) -> Tuple[np.ndarray, Trajectory]:
        """x0 [B, W, 63] of the windows, and the last window's trajectory (its x at every level,
        after inpainting), which the next window inpaints from; `carry` is the previous one's."""
        W = self.model.window
        cond = self.model.condition(c_norm)
        guided = self.w < 1.0
        x = np.stack([self.noise(p.index, 0) for p in plans]).astype(F32)
        traj = traj if traj is not None else Trajectory(self.steps, W)
        # inpainted frames' predictions are overwritten before use: the network skips them
        keep_from = max(0, min(p.overlap for p in plans) - self.before)
        for k, t in enumerate(self.sched.timesteps):
            self._inpaint(x, plans, carry, k)
            traj.put(k, x[-1])
            x0 = self._predict(x, int(t), cond, guided, keep_from, threads)
            z = np.stack([self.noise(p.index, k + 1) for p in plans])
            x = self.sched.step(x0, int(t), x, z)
        return x, traj

    @staticmethod
    def _inpaint(x: np.ndarray, plans: Sequence[WindowPlan], carry: Optional[Trajectory], k: int) -> None:
        W = x.shape[1]
        # In window order: with a hop below W/2 a window's source frames are themselves inpainted
        # (from the window before), and must be so first.
        for b, p in enumerate(plans):
            if p.overlap:
                src = x[b - 1] if b > 0 else carry.get(k)  # type: ignore[union-attr]
                x[b, : p.overlap] = src[W - p.overlap:]

    def _predict(self, x: np.ndarray, t: int, cond: Condition, guided: bool, keep_from: int,
                 threads: Optional[int]) -> np.ndarray:
        if not guided:
            return self.model.denoise(x, t, cond, keep_from=keep_from, threads=threads)
        B = x.shape[0]
        both = self.model.denoise(np.concatenate([x, x]), t, cond, uncond_rows=B, keep_from=keep_from,
                                  threads=threads)
        cond_pred, uncond = both[:B], both[B:]
        return uncond + F32(self.w) * (cond_pred - uncond)


def _make_noise(model: Model, seed: int, noise: Optional[NoiseSource]) -> NoiseSource:
    return noise if noise is not None else SeededNoise(seed, (model.window, 63))


def _to_motion(model: Model, disp: np.ndarray, x0: np.ndarray, root0: np.ndarray, start: int,
               vertical_th: bool) -> Motion:
    """Normalized displacement [n, 3] + pose [n, 63] -> Motion, root continuing from root0."""
    norm = np.concatenate([disp, x0], axis=1).astype(F32)
    if vertical_th:
        small = np.abs(norm[:, 1]) < VERTICAL_TH
        norm[small, 1] = 0.0
    poses = model.normalizer.denormalize_poses(norm)
    root = (root0 + np.cumsum(poses[:, :3].astype(np.float64), axis=0)).astype(F32)
    rel = poses[:, 3:].reshape(-1, 21, 3)
    joints = np.concatenate([root[:, None], root[:, None] + rel], axis=1)
    return Motion(joints, root, rel, norm, start=start)


def _slice(m: Motion, a: int, b: int) -> Motion:
    return m.frames(a, b)


def _check_insole(insole_raw: np.ndarray, where: str = "insole") -> np.ndarray:
    a = np.asarray(insole_raw, F32)
    if a.ndim != 2 or a.shape[1] != 50:
        raise S2MError(f"{where} has shape {a.shape}, [F, 50] feature frames expected (docs/authors-model.md §1)")
    bad = ~np.isfinite(a)
    if bad.any():
        f, c = np.argwhere(bad)[0]
        raise S2MError(f"{where} frame {f} feature {c} is not finite; fill or drop gaps before reconstructing")
    return a


def reconstruct(model: Model, insole_raw: np.ndarray, *, steps: Optional[int] = None, sampler: str = "ddpm",
                w: float = 1.0, seed: int = 0, noise: Optional[NoiseSource] = None,
                vertical_th: bool = False, batch: Optional[int] = None, contact: bool = False,
                hop: Optional[int] = None, segments: Sequence[int] = (), seam: int = 0) -> Motion:
    """Reconstruct a whole recorded sequence: insole_raw [F, 50] dataset units -> exactly F poses.

    Windows `hop` frames apart (default W/2, the authors'; module docstring). `segments`: the frames
    after a clock gap (`segment_starts`); each segment is reconstructed alone (module docstring,
    "Segments"), its root from the origin.

    The network's own output unless `contact` is set: then the contact stage (contact.py) plants the
    feet the insoles say are down, with reference forces from the whole clip. `seam` > 0: each
    window's first emitted poses continue from the last pose emitted before them, the offset let go
    over `seam` frames (seams.py); 0, the default, is the authors' output.

    Windows run in chunks of `batch` denoised together, one batched network call per step
    (default `model.call_windows`: three windows per core with worker processes, whose matrix
    products of 900 rows amortise BLAS's packing of the weights). With worker processes (the default on Linux) each
    call's windows are shared between the processes (and the first window, the only one whose
    inpainted frames are predicted too, runs alone); with parallel="threads" each thread runs
    whole chunks of two, one step behind the chunk before, and an injected `noise` is then called
    from those threads (each window's draws from one thread, in order).
    """
    batch = max(1, batch or model.call_windows)
    raw = _check_insole(insole_raw)
    W = model.window
    hop = check_hop(hop, W)
    plans = plan_windows(len(raw), W, hop)
    starts = sorted(k for k in set(int(k) for k in segments) if 0 < k < len(raw))
    if starts:
        bounds = [0, *starts, len(raw)]
        parts, windows = [], 0
        for a, b in zip(bounds[:-1], bounds[1:]):
            own = raw[a:b] if b - a >= W else np.concatenate([raw[a:b], np.repeat(raw[b - 1:b], W - (b - a), axis=0)])
            m = reconstruct(model, own, steps=steps, sampler=sampler, w=w, seed=seed, noise=noise,
                            vertical_th=vertical_th, batch=batch, contact=contact, hop=hop, seam=seam)
            windows += int(m.info["windows"])
            parts.append(m.frames(0, b - a).shifted(start=a))
        motion = Motion.concat(parts)
        motion.info = {**m.info, "frames": len(raw), "windows": windows, "segments": len(parts)}
        return motion
    c_norm = model.normalizer.normalize_insole(raw)
    windows = np.stack([c_norm[p.start: p.start + W] for p in plans])  # [n_windows, W, 50]
    seam = check_seam(seam)
    core = _Sampler(model, steps, sampler, w, _make_noise(model, seed, noise), before=SEAM_ROWS if seam else 0)
    execution = model.execution
    starts = list(range(0, len(plans), batch))
    if execution.splits_windows and batch > 1 and len(plans) > 1:
        # The first window is the only one that needs every frame predicted (the others' last
        # layer skips their inpainted half): alone, its chunk-mates need not compute those rows.
        starts = [0, *range(1, len(plans), batch)]
    ends = starts[1:] + [len(plans)]
    chunks = [(plans[a:b], windows[a:b]) for a, b in zip(starts, ends)]
    x0s: List[np.ndarray] = [np.empty(0)] * len(chunks)
    n_chains = min(execution.chains, len(chunks))
    if n_chains == 1:  # the model splits each call over its cores
        carry = None
        for j, (ps, cs) in enumerate(chunks):
            x0s[j], carry = core.run(ps, cs, carry)
    else:
        # Chunk j's chain needs chunk j-1's last window at each level, not its end: each thread
        # runs every n-th chunk, one step behind the chunk before it, and no step waits for
        # the other threads (a late thread only delays the chunk after its own).
        trajs: Dict[int, Trajectory] = {}  # only the chunks in flight: 5 MB each at the authors' size
        lock = threading.Lock()
        failed = []

        def traj(j: int) -> Trajectory:
            with lock:
                if j not in trajs:
                    trajs[j] = Trajectory(core.steps, W)
                    if failed:
                        trajs[j].fail()
                return trajs[j]

        def chains(member: int) -> None:
            try:
                for j in range(member, len(chunks), n_chains):
                    ps, cs = chunks[j]
                    x0s[j], _ = core.run(ps, cs, traj(j - 1) if j else None, traj(j), threads=1)
                    with lock:
                        trajs.pop(j - 1, None)  # chunk j was its only reader
            except BaseException:
                with lock:
                    failed.append(True)
                    for tr in trajs.values():
                        tr.fail()  # nobody waits for a chain that will not come
                raise

        execution.run_chains(chains, n_chains)
    x0_all = np.concatenate(x0s)
    disp_all = np.concatenate([model.displacement(cs) for _, cs in chunks])
    disp = np.concatenate([disp_all[p.index, p.emit_from:] for p in plans])
    rows: List[np.ndarray] = []
    for p in plans:  # in order: a seam is blended onto the pose emitted before it
        x = x0_all[p.index]
        new = x[p.emit_from:]
        if seam and p.emit_from > 0:
            new = blend_seam(new, x[p.emit_from - 1], rows[-1][-1], seam)
        rows.append(new)
    pose = np.concatenate(rows)
    motion = _to_motion(model, disp, pose, np.zeros(3, F32), 0, vertical_th)
    at = 0
    for p in plans:  # each window's emitted frames, in order
        n = W - p.emit_from
        check_window_output(_slice(motion, at, at + n), p.index)
        at += n
    motion.info = {"frames": len(raw), "windows": len(plans), "steps": core.steps, "sampler": sampler, "w": w,
                   "hop": hop, "seam": seam}
    if contact:
        from .contact import apply_contact  # contact.py builds on this module's Motion

        info = motion.info
        motion = apply_contact(motion, raw)
        motion.info = {**info, "contact": "on"}
    return motion


class Reconstructor:
    """Streaming reconstruction: `push(frames)` as insole frames arrive, `flush()` at the end.

    Gives the same poses as `reconstruct` on the same input, noise, `hop` and `seam` (without
    `catch_up`, or with it where no push brings more than a window needs): a window runs as soon
    as its W frames are in (the first after W frames, each later one `hop` frames after the one
    before, emitting those `hop` frames); `flush` runs the clip-end window for the frames left over.
    With `catch_up`, a push that brings more than the next window needs runs one window emitting
    them all, up to W/2 (module docstring, "Catching up"). With `contact`
    each window's new poses also go through the causal contact stage (contact.ContactStage, its
    state carried from window to window): no latency beyond the window itself.
    """

    def __init__(self, model: Model, *, steps: Optional[int] = None, sampler: str = "ddpm", w: float = 1.0,
                 seed: int = 0, noise: Optional[NoiseSource] = None, vertical_th: bool = False,
                 contact: bool = False, hop: Optional[int] = None, catch_up: bool = False,
                 seam: int = 0) -> None:
        self.model = model
        self.seam = check_seam(seam)
        self._last_pose: Optional[np.ndarray] = None  # [63] the last emitted pose, model units (seams)
        self.hop = check_hop(hop, model.window)
        self.catch_up = bool(catch_up)
        self.caught_up = 0  # windows that emitted more than `hop` frames to catch up
        self.vertical_th = vertical_th
        self._contact = None
        if contact:
            from .contact import ContactStage  # contact.py builds on this module's Motion

            self._contact = ContactStage()
        self._core = _Sampler(model, steps, sampler, w, _make_noise(model, seed, noise),
                              before=SEAM_ROWS if self.seam else 0)
        self._buf = np.empty((0, 50), F32)  # the frames of the window being filled, and beyond
        self._buf_start = 0  # session frame index of _buf[0]
        self._received = 0
        self._emitted = 0
        self._windows = 0  # in the session
        self._segment = 0  # session frame of the current segment's first frame
        self._segment_windows = 0  # windows run in the current segment: the next one's index
        self._carry: Optional[Trajectory] = None
        self._root = np.zeros(3, F32)
        self._closed = False

    @property
    def steps(self) -> int:
        return self._core.steps

    @property
    def segment_start(self) -> int:
        """Session frame where the current segment began."""
        return self._segment

    def frames_needed(self) -> int:
        """Frames still to push before the next window runs (at least 1)."""
        W = self.model.window
        start = self._segment if self._segment_windows == 0 else self._emitted + self.hop - W
        return max(1, start + W - self._received)

    def continue_seam_from(self, other: Reconstructor) -> None:
        """Blend this reconstructor's next seam onto the last pose `other` emitted (a reconstructor
        replacing `other` whose own windows so far only repeated frames `other` emitted)."""
        self._last_pose = None if other._last_pose is None else other._last_pose.copy()

    def frames_usable(self) -> int:
        """The most frames a push can bring that the next window uses all of: frames_needed(), and
        with catch_up, once the segment's first window has run, up to W/2 - hop more."""
        extra = self.model.window // 2 - self.hop if self.catch_up and self._segment_windows else 0
        return self.frames_needed() + extra

    def new_segment(self) -> Motion:
        """A clock gap: finish the current segment (its clip-end window, or one padded window when it
        is shorter than W) and start the next afresh, as at the start of a clip (module docstring).
        Returns the poses that finished the segment."""
        if self._closed:
            raise S2MError("new_segment after flush: start a new Reconstructor for a new session")
        if self._received == self._segment:
            return self._join([])
        out = self._join([self._finish()])
        self._segment = self._received
        self._segment_windows = 0
        self._carry = None
        self._root = np.zeros(3, F32)
        self._last_pose = None
        if self._contact is not None:
            from .contact import ContactStage

            self._contact = ContactStage()
        self._buf = self._buf[self._segment - self._buf_start:]
        self._buf_start = self._segment
        return out

    def push(self, frames: np.ndarray) -> Motion:
        """Add raw insole frames [n, 50]; returns the pose frames finished by them (maybe none)."""
        if self._closed:
            raise S2MError("push after flush: start a new Reconstructor for a new session")
        new = _check_insole(np.atleast_2d(frames), f"frames {self._received}..")
        self._buf = np.concatenate([self._buf, new])
        self._received += len(new)
        W, hop = self.model.window, self.hop
        out = []
        while True:
            first = self._segment_windows == 0
            h = min(W // 2, max(hop, self._received - self._emitted)) if self.catch_up else hop
            start = self._segment if first else self._emitted + h - W
            if self._received < start + W:
                break
            overlap = 0 if first else W - h
            self.caught_up += int(not first and h > hop)
            out.append(self._run(WindowPlan(self._segment_windows, start, overlap)))
        return self._join(out)

    def flush(self) -> Motion:
        """End of the session: reconstruct the frames not yet covered by a full window."""
        self._closed = True
        W = self.model.window
        if self._received < W:
            raise S2MError(f"session ended after {self._received} frames; at least {W} are needed for one window")
        return self._join([self._finish()])

    def _finish(self) -> Motion:
        """The current segment's last poses: its clip-end window, or one window padded with the
        segment's last frame when the segment is shorter than W (only its own frames are kept)."""
        W = self.model.window
        r = self._received - self._emitted
        if r == 0:
            return self._join([])
        n = self._received - self._segment
        if n >= W:
            return self._run(WindowPlan(self._segment_windows, self._received - W, W - r))
        own = self._buf[self._segment - self._buf_start:]
        padded = np.concatenate([own, np.repeat(own[-1:], W - n, axis=0)])
        return self._run(WindowPlan(0, self._segment, 0), raw=padded, keep=n)

    def _run(self, plan: WindowPlan, raw: Optional[np.ndarray] = None, keep: Optional[int] = None) -> Motion:
        W = self.model.window
        if raw is None:
            lo = plan.start - self._buf_start
            raw = self._buf[lo: lo + W]
        c = self.model.normalizer.normalize_insole(raw)[None]
        x0, self._carry = self._core.run([plan], c, self._carry)
        disp = self.model.displacement(c)
        if isinstance(self._core.noise, SeededNoise):
            self._core.noise.forget(plan.index)
        end = W if keep is None else plan.emit_from + keep
        pose = x0[0, plan.emit_from:end]
        if self.seam and plan.emit_from > 0 and self._last_pose is not None:
            pose = blend_seam(pose, x0[0, plan.emit_from - 1], self._last_pose, self.seam)
        self._last_pose = pose[-1].copy()
        m = _to_motion(self.model, disp[0, plan.emit_from:end], pose, self._root,
                       self._emitted, self.vertical_th)
        check_window_output(m, self._windows)
        self._root = m.root[-1].copy()
        if self._contact is not None:
            lo = self._emitted - self._buf_start
            m = self._contact.process(m, self._buf[lo: lo + len(m)])
        self._emitted += len(m)
        self._windows += 1
        self._segment_windows += 1
        # keep only what the next window can need: the last W frames before the next start (of
        # this segment: the frames of the one before are never needed again)
        keep_from = max(self._segment, self._emitted - W)
        self._buf = self._buf[keep_from - self._buf_start:]
        self._buf_start = keep_from
        return m

    def _join(self, parts: List[Motion]) -> Motion:
        parts = [p for p in parts if len(p)]
        if parts:
            return Motion.concat(parts)
        e = np.empty
        extra = {"contact": e((0, 4), np.uint8), "lock": e((0, 2), F32)} if self._contact is not None else {}
        return Motion(e((0, 22, 3), F32), e((0, 3), F32), e((0, 21, 3), F32), e((0, 66), F32), start=self._emitted,
                      **extra)

