"""`s2m run --source i2c:LEFT,RIGHT`: two DIY insoles on emulated I2C buses, through the real CLI.

The subprocess finds a stand-in `smbus2` module first on its path: its SMBus opens the emulated
chips of test_i2c.py (four ADS1115 and an MPU-6050 per bus) instead of a /dev/i2c-N device, the
hardware boundary and nothing else. The bus paths are real files, so the command's checks for a
missing bus run as on a board.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO

from firmware_bridge import BridgeError
from firmware_bridge.i2c_source import I2CSource, parse_i2c_spec
from firmware_bridge.sources import parse_spec
from s2m_embedded.random_bundle import model_config, random_bundle

TESTS = Path(__file__).resolve().parent
BASE_V = {"L": 0.10, "R": 0.20}  # cell k of a side reads BASE_V + 0.05 k volts

FAKE_SMBUS = textwrap.dedent('''
    """Stand-in for smbus2: SMBus(path) opens emulated chips (tests/test_i2c.py)."""
    import errno, os, sys
    sys.path.insert(0, os.environ["S2M_TEST_DIR"])
    import numpy as np
    from test_i2c import diy_bus, set_cells

    class SMBus:
        def __init__(self, path):
            name = os.path.basename(str(path))
            if not os.path.exists(str(path)):
                raise OSError(errno.ENOENT, "No such file or directory")
            self._bus, adcs, imu = diy_bus()
            set_cells(adcs, {"L": 0.10, "R": 0.20}[name[-1]] + 0.05 * np.arange(16))
            if "noimu" in name:
                del self._bus.devices[0x68]

        def __getattr__(self, name):
            return getattr(self._bus, name)

        def close(self):
            pass
''')


@pytest.fixture(scope="module")
def rig(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("i2c")
    fake = root / "fake"
    fake.mkdir()
    (fake / "smbus2.py").write_text(FAKE_SMBUS)
    buses = {}
    for name in ("i2c-1-L", "i2c-3-R", "i2c-5-noimu-R"):
        (root / name).write_text("")
        buses[name] = root / name
    model = random_bundle(root / "tiny.s2m.npz", model_config(hidden_dim=16, num_layers=1, transformer_n_heads=2,
                                                              transformer_d_ff=24, input_T=8, diffusion_T=4))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(fake), str(REPO)]), "S2M_TEST_DIR": str(TESTS)}
    return {"root": root, "buses": buses, "model": model, "env": env}


def s2m_run(rig: dict, *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "s2m_embedded.cli", "run", "--model", str(rig["model"]), *args],
                          capture_output=True, text=True, timeout=timeout, env=rig["env"], cwd=rig["root"])


def test_run_reconstructs_from_two_diy_insoles(rig: dict, tmp_path: Path) -> None:
    b = rig["buses"]
    out, record = tmp_path / "live.npz", tmp_path / "session.txt"
    spec = f"i2c:{b['i2c-1-L']},{b['i2c-3-R']}?rate=100"
    run = s2m_run(rig, "--source", spec, "--duration", "3", "--steps", "2", "-o", str(out), "--record", str(record))
    assert run.returncode == 0, run.stderr
    assert "Traceback" not in run.stderr and "stopped (--duration 3 s reached)" in run.stderr, run.stderr

    npz = np.load(out)
    F = len(npz["global_joints"])
    assert F >= 30 and np.isfinite(npz["global_joints"]).all()  # a second or more of poses
    insole = npz["insole"]
    for side, first in (("L", 0), ("R", 25)):
        expected = 10.0 * (BASE_V[side] + 0.05 * np.arange(16))  # default calibration: 10 N/cm² per V
        np.testing.assert_allclose(insole[:, first:first + 16], np.broadcast_to(expected, (F, 16)), atol=2e-3)
    np.testing.assert_allclose(np.diff(npz["t"]), 1 / 30, atol=1e-6)
    config = json.loads(str(npz["config"]))
    assert config["source"] == spec and config["clock"] == "host"

    header = record.read_text(encoding="utf-8").splitlines()
    assert f"# Source: {spec}" in header and "# Clock: host" in header


@pytest.mark.parametrize("spec_of, words", [
    (lambda b: f"i2c:{b['i2c-1-L']}", ("left and the right", "i2c:/dev/i2c-1,/dev/i2c-3")),
    (lambda b: f"i2c:{b['i2c-1-L']},/dev/s2m-no-such-bus", ("/dev/s2m-no-such-bus", "ls /dev/i2c-*")),
    (lambda b: f"i2c:{b['i2c-1-L']},{b['i2c-3-R']}?imu=bmi160", ("imu='bmi160'", "mpu6050")),
    (lambda b: f"i2c:{b['i2c-1-L']},{b['i2c-5-noimu-R']}", ("0x68",)),
    (lambda b: "spi:/dev/spidev0.0", ("unknown kind 'spi'", "i2c:")),
])
def test_bad_i2c_sources_are_refused_in_one_line(rig: dict, spec_of, words) -> None:
    run = s2m_run(rig, "--source", spec_of(rig["buses"]), "--duration", "1", "--discard", timeout=30)
    assert run.returncode == 2, run.stderr
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in run.stderr, run.stderr
    for word in words:
        assert word in lines[0], lines[0]


def test_spec_parsing() -> None:
    assert parse_spec("/dev/ttyACM0") == ("serial", "/dev/ttyACM0")
    assert parse_spec("serial:/dev/ttyUSB1") == ("serial", "/dev/ttyUSB1")
    assert parse_spec("socket://localhost:7000") == ("socket", "socket://localhost:7000")
    assert parse_spec("udp://0.0.0.0:8888") == ("udp", "udp://0.0.0.0:8888")
    assert parse_spec("i2c:/dev/i2c-1,/dev/i2c-3") == ("i2c", "/dev/i2c-1,/dev/i2c-3")
    spec = parse_i2c_spec("/dev/i2c-1,/dev/i2c-3?imu=lsm6ds3&rate=50&calibration=l.json,r.json")
    assert spec.buses == ("/dev/i2c-1", "/dev/i2c-3") and spec.imu == "lsm6ds3" and spec.rate_hz == 50
    assert spec.calibrations == ("l.json", "r.json")
    for bad in ("/dev/i2c-1,/dev/i2c-3?rate=0", "/dev/i2c-1,/dev/i2c-3?colour=red", "a,b?calibration=x.json"):
        with pytest.raises(BridgeError):
            parse_i2c_spec(bad)


def test_i2c_source_keeps_reading_after_a_bus_error() -> None:
    from test_i2c import diy_bus, no_sleep, set_cells

    from firmware_bridge.diy_insole import DiyInsole

    insoles, adcs_by_side = [], {}
    for side in ("L", "R"):
        bus, adcs, _ = diy_bus()
        set_cells(adcs, BASE_V[side] + 0.05 * np.arange(16))
        insoles.append(DiyInsole(bus, side, sleep=no_sleep))
        adcs_by_side[side] = (bus, adcs)
    with I2CSource(insoles, rate_hz=200) as source:
        first = [source.get(timeout=2.0) for _ in range(10)]
        bus_r, adcs_r = adcs_by_side["R"]
        del bus_r.devices[0x48]  # the right insole's first ADC stops answering
        deadline_samples = [source.get(timeout=2.0) for _ in range(40)]
        bus_r.attach(0x48, adcs_r[0])
        stats_mid = source.stats()
        later = [source.get(timeout=2.0) for _ in range(200)]
    assert all(s is not None for s in first + deadline_samples + later)
    assert stats_mid.bus_errors >= 1 and source.last_error is not None and "R:" in source.last_error
    assert {s.side for s in later[-50:]} == {"L", "R"}  # the right insole came back


def test_run_reads_a_network_stream_through_the_same_registry(rig: dict, tmp_path: Path) -> None:
    """`--source udp://` opens net_source.NetSource: records sent from here come back as poses."""
    import socket
    import time

    from firmware_bridge.net_source import DEFAULT_MAP

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    out = tmp_path / "net.npz"
    run = subprocess.Popen([sys.executable, "-m", "s2m_embedded.cli", "run", "--model", str(rig["model"]),
                            "--source", f"udp://127.0.0.1:{port}", "--steps", "2", "--idle-exit", "1",
                            "-o", str(out)], stderr=subprocess.PIPE, text=True, env=rig["env"], cwd=rig["root"])
    try:
        assert run.stderr is not None
        banner = run.stderr.readline()  # printed once the source is open
        assert f"udp://127.0.0.1:{port}" in banner, banner
        left, right = np.zeros(25, np.float32), np.zeros(25, np.float32)
        left[:16], right[:16] = 1.0 + 0.5 * np.arange(16), 2.0 + 0.5 * np.arange(16)
        left[18] = right[18] = 1.0  # standing still: 1 g along the IMU's z
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            for k in range(300):  # 3 s of a 100 Hz stream, sent at about 10 x real time
                tx.sendto(DEFAULT_MAP.format(1_000_000 + 10_000 * k, left, right).encode(), ("127.0.0.1", port))
                time.sleep(0.001)
        _, rest = run.communicate(timeout=60)
    finally:
        run.kill()
    assert run.returncode == 0, rest
    npz = np.load(out)
    assert len(npz["global_joints"]) >= 60
    np.testing.assert_allclose(npz["insole"][:, :16], np.broadcast_to(left[:16], (len(npz["insole"]), 16)))
    np.testing.assert_allclose(npz["insole"][:, 25:41], np.broadcast_to(right[:16], (len(npz["insole"]), 16)))
