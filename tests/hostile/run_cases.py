"""Run one parser over crafted inputs in this process, under an address-space limit, and print JSON.

    python run_cases.py KIND CASES.json LIMIT_MB

KIND is checkpoint, config, bundle, session or recording (any `s2m replay` input). The limit
is set after the imports, at the process's current address-space size + LIMIT_MB, so any input
that makes the parser grow by more raises MemoryError (reported as "memory") instead of taking
the machine.
"""
from __future__ import annotations

import json
import resource
import sys
import time
import warnings
from pathlib import Path


def status_kb(field: str) -> int:
    """VmSize (address space), VmRSS or VmHWM (peak resident set, of this program since exec)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"no {field}")


def main() -> int:
    kind, cases_file, limit_mb = sys.argv[1], sys.argv[2], int(sys.argv[3])
    cases = json.loads(Path(cases_file).read_text())
    warnings.simplefilter("error")  # a RuntimeWarning on a crafted input is a defect too

    from firmware_bridge.errors import BridgeError
    from s2m_embedded import bundle
    from s2m_embedded.errors import S2MError
    from s2m_embedded.inputs import load_input
    from s2m_embedded.session_file import read_session
    from weights_tools import convert, torch_zip
    from weights_tools.errors import WeightsError

    parse = {"checkpoint": torch_zip.load, "config": lambda p: convert.read_config(Path(p)),
             "bundle": bundle.read, "session": read_session, "recording": lambda p: load_input(Path(p))}[kind]
    refusals = (WeightsError, S2MError, BridgeError)
    base = status_kb("VmSize")
    limit = (base + limit_mb * 1024) * 1024
    resource.setrlimit(resource.RLIMIT_AS, (limit, resource.getrlimit(resource.RLIMIT_AS)[1]))
    rss_before = status_kb("VmRSS")
    results = []
    for name, path in cases:
        t0 = time.perf_counter()
        try:
            parse(path)
            outcome, message = "accepted", ""
        except refusals as e:
            outcome, message = "refused", str(e)
        except MemoryError:
            outcome, message = "memory", "MemoryError"
        except BaseException as e:  # noqa: BLE001 - every other exception is what this run looks for
            outcome, message = "crash", f"{type(e).__name__}: {str(e)[:300]}"
        results.append({"name": name, "path": path, "outcome": outcome, "message": message,
                         "seconds": round(time.perf_counter() - t0, 3),
                         "hwm_kb": status_kb("VmHWM")})
    print(json.dumps({"base_vm_kb": base, "limit_mb": limit_mb, "rss_before_kb": rss_before,
                      "hwm_after_kb": status_kb("VmHWM"), "results": results}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
