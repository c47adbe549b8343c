"""CoreChooser: a call on all cores or on one, from the latest calls' own times."""
from __future__ import annotations

import numpy as np

from s2m_embedded.model import load_model
from s2m_embedded.parallel.execution import CoreChooser
from s2m_embedded.random_bundle import AUTHORS_CONFIG, random_bundle

KIND = (1, 1, 50)


def _drive(chooser: CoreChooser, seconds: dict, calls: int) -> list:
    picks = []
    for _ in range(calls):
        n = chooser.pick(KIND)
        picks.append(n)
        chooser.record(KIND, n, seconds[n])
    return picks


def test_keeps_all_cores_while_they_are_faster_and_probes_one() -> None:
    chooser = CoreChooser(2, probe=20, keep=3)
    picks = _drive(chooser, {2: 0.007, 1: 0.013}, 100)
    assert picks[:5] == [2, 2, 1, 1, 1]  # both measured early, the preferred one first
    assert picks[20:23] == [1, 1, 1] and picks[23] == 2  # a probe: 3 calls in a row every 20
    assert picks.count(1) == 3 + 4 * 3
    assert chooser.choices()[KIND] == 2


def test_moves_to_one_core_when_the_split_call_is_slowed_and_back_when_it_recovers() -> None:
    chooser = CoreChooser(2, probe=8, keep=3)
    _drive(chooser, {2: 0.007, 1: 0.013}, 20)
    assert chooser.choices()[KIND] == 2
    picks = _drive(chooser, {2: 0.080, 1: 0.045}, 40)  # other programs on the cores: meetings wait
    assert chooser.choices()[KIND] == 1 and picks[-8:].count(1) >= 5
    _drive(chooser, {2: 0.007, 1: 0.013}, 80)  # quiet again: the probes see it
    assert chooser.choices()[KIND] == 2


def test_a_moment_of_slow_split_calls_costs_one_probe_period() -> None:
    chooser = CoreChooser(2, probe=24, keep=5)
    _drive(chooser, {2: 0.007, 1: 0.013}, 30)
    _drive(chooser, {2: 0.080, 1: 0.013}, 5)  # a burst of input or another program, briefly
    assert chooser.choices()[KIND] == 1
    picks = _drive(chooser, {2: 0.007, 1: 0.013}, 30)  # all quiet again
    # the next probe measures both cores afresh: back on them at once, not after `keep` probes
    assert chooser.choices()[KIND] == 2 and picks[-5:] == [2] * 5


def test_margin_keeps_a_choice_against_a_near_tie() -> None:
    chooser = CoreChooser(2, probe=4)
    _drive(chooser, {2: 0.010, 1: 0.0095}, 50)  # 5 % apart: within the 10 % margin
    assert chooser.choices()[KIND] == 2


def test_adaptive_model_gives_the_same_predictions(tmp_path) -> None:
    path = random_bundle(tmp_path / "m.s2m.npz", dict(AUTHORS_CONFIG, hidden_dim=64, transformer_d_ff=96,
                                                          diffusion_T=20))
    fixed = load_model(path, threads=2, adaptive=False)
    adaptive = load_model(path, threads=2, adaptive=True)
    rng = np.random.default_rng(0)
    c = rng.standard_normal((1, 100, 50)).astype(np.float32)
    x = rng.standard_normal((1, 100, 63)).astype(np.float32)
    cond_f, cond_a = fixed.condition(c), adaptive.condition(c)
    for t in range(1, 21):
        assert np.abs(adaptive.denoise(x, t, cond_a, keep_from=50) - fixed.denoise(x, t, cond_f, keep_from=50)).max() \
            <= 1e-5
    chooser = adaptive.execution.chooser
    assert chooser is not None and chooser.calls == 20 and fixed.execution.chooser is None
    assert 1 <= chooser.one_core_calls < 20  # both were tried
