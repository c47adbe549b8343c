"""`s2m batch RECORDINGS_OR_DIRS... -o OUTDIR`: replay a whole corpus (batch.py).

    s2m batch study/ -o out/ [--model BUNDLE] [--steps 10] [--jobs 2] [--scheduler tcp://HOST:8786]
                            [--compare NEW_BUNDLE] [--format npz --format bvh]

Every OpenGo export and session recording in the folders (recursively) and every file named is
replayed as `s2m replay` would (contact stage and gait report included); outputs go under OUTDIR
with the inputs' relative names, with `summary.csv` and `summary.json`. A rerun skips what is
done for the same bundle and options.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .batch import FORMATS, BatchConfig, print_table, run_batch
from .cli_args import add_gain_argument, add_model_arguments, check_gain, model_path
from .errors import S2MError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("inputs", nargs="+", metavar="RECORDING_OR_DIR",
                        help="recordings (OpenGo exports, session files, .npz) or folders searched recursively")
    parser.add_argument("-o", "--outdir", required=True, metavar="OUTDIR",
                        help="folder for the outputs (the inputs' relative names) and summary.csv/.json")
    add_model_arguments(parser)
    add_gain_argument(parser)
    parser.add_argument("--format", action="append", choices=FORMATS, metavar="FMT",
                        help="output format per recording: npz, bvh or jsonl (repeat for several; default npz)")
    parser.add_argument("--skeleton", metavar="BVH", help="skeleton template for .bvh outputs")
    parser.add_argument("--jobs", type=int, default=1, metavar="N",
                        help="local worker processes, each with a single-threaded model (default 1)")
    parser.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                        help="submit the recordings to this running Dask scheduler (pip install .[cluster])")
    parser.add_argument("--compare", metavar="OTHER_BUNDLE",
                        help="also reconstruct every recording with this bundle (same noise); report the differences")
    parser.add_argument("--force", action="store_true", help="redo recordings already done")
    parser.add_argument("--quiet", action="store_true", help="no progress line")


def run(args: argparse.Namespace) -> int:
    check_gain(args)
    if args.threads is not None:
        raise S2MError(f"--threads {args.threads}: s2m batch runs each model single-threaded; "
                       "use --jobs N for N recordings at once")
    if args.jobs < 1:
        raise S2MError(f"--jobs {args.jobs}: give at least 1")
    if args.scheduler and args.jobs != 1:
        raise S2MError("--jobs and --scheduler: give one (the cluster's workers set the parallelism)")
    if args.skeleton is not None and not Path(args.skeleton).is_file():
        raise S2MError(f"--skeleton {args.skeleton}: no such BVH file")
    model = model_path(args.model)
    if not model.is_file():
        raise S2MError(f"--model {model}: no such bundle")
    compare = Path(args.compare) if args.compare else None
    if compare is not None and not compare.is_file():
        raise S2MError(f"--compare {compare}: no such bundle")
    outdir = Path(args.outdir)
    if outdir.exists() and not outdir.is_dir():
        raise S2MError(f"-o {outdir}: is a file; give a folder")
    options = {"steps": args.steps, "sampler": args.sampler, "w": args.w, "seed": args.seed,
               "vertical_th": bool(args.vertical_th), "contact": args.contact, "gain": args.gain,
               "calibration": args.calibration, "hop": args.hop, "seam_blend": args.seam_blend, "max_gap": args.max_gap,
               "skeleton": str(Path(args.skeleton).resolve()) if args.skeleton else None}
    cfg = BatchConfig(outdir=outdir, model=model, options=options, formats=list(dict.fromkeys(args.format or ["npz"])),
                      jobs=args.jobs, scheduler=args.scheduler, compare=compare, quiet=args.quiet, force=args.force)
    try:
        rows = run_batch(args.inputs, cfg)
    except KeyboardInterrupt:
        print(f"s2m batch: interrupted; {outdir / 'summary.json'} lists what finished; run again to resume",
              file=sys.stderr)
        return 130
    print_table(rows, compare is not None)
    failed = [r for r in rows if r.get("status") == "failed"]
    print(f"s2m batch: {len(rows)} recordings, {len(failed)} failed; wrote {outdir / 'summary.csv'} and "
          f"{outdir / 'summary.json'}", file=sys.stderr)
    return 1 if failed else 0
