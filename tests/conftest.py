"""Shared test helpers: where the fixtures are, and whether torch may be skipped.

Under `.ci/run`, S2M_REQUIRE_TORCH=1 and S2M_FIXTURES point at ../shared/fixtures: a test that
would skip for want of torch or of shared/ fails instead, so CI cannot pass by skipping.
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
# Every core, as the tests expect, rather than the start-up measurement (cores.py), whose choice on
# a shared machine depends on what else runs; tests/test_cores.py measures with this unset.
os.environ.setdefault("S2M_THREADS", str(len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                                         else os.cpu_count() or 1))
SHARED = Path(os.environ.get("S2M_SHARED", REPO.parent / "shared"))
# How much longer than here a subprocess may take to answer: Python and NumPy start ~10x slower under
# qemu-user emulation (tools/arm64_check.sh sets it), so waits sized for a real CPU would time out.
SLOWDOWN = max(1.0, float(os.environ.get("S2M_TEST_SLOWDOWN", "1") or 1))


def _missing(reason: str) -> None:
    if os.environ.get("S2M_REQUIRE_TORCH") == "1":
        pytest.fail(f"{reason} (S2M_REQUIRE_TORCH=1 forbids skipping)")
    pytest.skip(reason)


def require_torch():
    """Import and return torch, or skip (fail under S2M_REQUIRE_TORCH=1)."""
    try:
        import torch
    except ImportError:
        _missing("torch is not installed: pip install -e .[parity]")
    torch.set_num_threads(max(1, os.cpu_count() or 1))
    return torch


GET_SHARED = ("the project's shared data folder (recordings, skeletons, fixtures) goes beside the checkout "
              "as ../shared")


def shared_path(*parts: str) -> Path:
    """A path under ../shared (fixtures come from $S2M_FIXTURES when set, the rest from $S2M_SHARED),
    or skip/fail with a reason naming the variable that would find it."""
    if parts and parts[0] == "fixtures" and os.environ.get("S2M_FIXTURES"):
        p = Path(os.environ["S2M_FIXTURES"]).joinpath(*parts[1:])
        where = "$S2M_FIXTURES"
    elif parts and parts[0] == "fixtures":
        p = SHARED.joinpath(*parts)
        where = "$S2M_FIXTURES=/path/to/shared/fixtures (or $S2M_SHARED)"
    else:
        p = SHARED.joinpath(*parts)
        where = "$S2M_SHARED=/path/to/shared"
    if not p.exists():
        _missing(f"{p} not found: {GET_SHARED}, or set {where}")
    return p


@pytest.fixture
def official_dir() -> Path:
    return shared_path("fixtures", "official")


@pytest.fixture
def recordings_dir() -> Path:
    return shared_path("recordings")


@pytest.fixture
def skeletons_dir() -> Path:
    return shared_path("skeletons")
