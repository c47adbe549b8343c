"""`s2m info BUNDLE`: what a converted bundle holds and where it came from.
`s2m info --system`: the BLAS NumPy loaded (library, vendor, threading, controllable) and the cores."""
from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

from . import bundle
from .errors import S2MError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("bundle", nargs="?", help="a .s2m.npz written by s2m-convert")
    p.add_argument("--system", action="store_true",
                   help="describe this machine instead: NumPy's BLAS (library, threading, controllable) and cores")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")


def system_summary() -> dict:
    import os

    from . import blas, cores
    from .kernels import available_cores, default_threads

    n = available_cores()
    prefix = cores.machine_key(n, "")
    measured = {k[len(prefix):]: v for k, v in cores.entries().items() if k.startswith(prefix)}
    return {"blas": blas.describe(), "cores_available": n,
            "cores_used": default_threads() if os.environ.get("S2M_THREADS") else None,
            "cores_measured": measured, "cores_cache": str(cores.cache_path()),
            "workers_possible": blas.oversubscription_safe(), "warning": blas.warning()}


def run_system(as_json: bool) -> int:
    s = system_summary()
    if as_json:
        print(json.dumps(s, indent=1))
        return 0
    b = s["blas"]
    print(f"numpy {b['numpy']}, BLAS {b['vendor']} ({b['threading']}): {b['library'] or 'no BLAS library found'}")
    control = f"thread count controllable (now {b['threads']})" if b["controllable"] else \
        "thread count not controllable"
    print(f"  {control}; {'single-threaded: ' if b['threading'] == 'single-threaded' else ''}"
          f"worker processes {'can' if s['workers_possible'] else 'cannot'} share the cores without oversubscribing")
    if s["cores_used"] is not None:
        print(f"  cores available {s['cores_available']}, used {s['cores_used']} (S2M_THREADS)")
    else:
        print(f"  cores available {s['cores_available']}; used: one or all, whichever a live step runs faster "
              "(measured when a model loads; S2M_THREADS or --threads to choose)")
        for model, e in s["cores_measured"].items():
            print(f"    {model}: {e.get('threads')} (1 core {e.get('one_ms')} ms, all {e.get('all_ms')} ms a step; "
                  f"cached in {s['cores_cache']})")
    if s["warning"]:
        print(s["warning"])
    return 0


def run(args: argparse.Namespace) -> int:
    if args.system:
        return run_system(args.json)
    if args.bundle is None:
        raise S2MError("give a bundle (.s2m.npz) or --system")
    path = Path(args.bundle)
    manifest, arrays = bundle.read(path)
    data = path.read_bytes()
    cfg = manifest["config"]
    counts = {net: int(sum(v.size for v in a.values())) for net, a in arrays.items()}
    steps, sampler, recorded = bundle.recommended_sampling(manifest)
    summary = {
        "bundle": str(path),
        "format": f"{manifest['format']} v{manifest['version']}",
        "bytes": len(data),
        "sha256": hashlib.sha256(data).hexdigest(),
        "normalizer_id": manifest["normalizer_id"],
        "converter": manifest.get("converter"),
        "parameters": counts,
        "defaults": {"steps": steps, "sampler": sampler, "recorded_in_bundle": recorded},
        "config": {k: cfg[k] for k in bundle.REQUIRED_CONFIG + ("prediction_mode", "p_uncond", "name")
                   if k in cfg},
        "sources": manifest.get("sources", {}),
    }
    if args.json:
        print(json.dumps(summary, indent=1))
        return 0
    print(f"{path}  ({summary['format']}, {len(data) / 1e6:.2f} MB)")
    print(f"  sha256         {summary['sha256']}")
    print(f"  normalizer id  {summary['normalizer_id']}")
    print(f"  converter      {summary['converter']}")
    where = "recorded in the bundle" if recorded else \
        f"none recorded: the runtime's fallback, {bundle.FALLBACK_STEPS} or the whole chain if shorter"
    print(f"  default steps  {steps} {sampler} ({where}; what replay, run, demo and bench use "
          "unless --steps is given)")
    for k, v in summary["config"].items():
        print(f"  {k:<20} {v}")
    for net, n in counts.items():
        print(f"  parameters  {net:<12} {n:>10,}")
    print(f"  parameters  {'total':<12} {sum(counts.values()):>10,}")
    for name, src in summary["sources"].items():
        print(f"  source  {name:<24} sha256 {src['sha256'][:16]}…")
    return 0
