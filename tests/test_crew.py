"""The model's worker crew: work reaches every member, errors surface, nobody is left waiting."""
import threading

import pytest

from s2m_embedded.parallel.crew import Broken, Crew, Rendezvous


def test_every_member_runs_its_part_and_meets_the_others():
    crew = Crew(3)
    meet = Rendezvous(3)
    seen, order = {}, []
    lock = threading.Lock()

    def work(i):
        seen[i] = threading.get_ident()
        with lock:
            order.append(("before", i))
        meet.wait(i)
        with lock:
            order.append(("after", i))

    for _ in range(50):  # reused, as every denoising step reuses it
        order.clear()
        crew.run(work, [0, 1, 2])
        assert [k for k, _ in order[:3]] == ["before"] * 3 and [k for k, _ in order[3:]] == ["after"] * 3
    assert seen[0] == threading.get_ident() and len(set(seen.values())) == 3
    crew.close()


def test_a_failing_member_raises_in_the_caller_and_frees_the_waiters():
    crew = Crew(2)
    meet = Rendezvous(2)

    def work(i):
        try:
            if i == 1:
                raise ValueError("member 1 failed")
            meet.wait(i)  # would wait forever without the abort
        except BaseException:
            meet.abort()
            raise

    with pytest.raises(ValueError, match="member 1 failed"):
        crew.run(work, [0, 1])
    crew.run(lambda i: None, [0, 1])  # the crew is still usable
    with pytest.raises(ValueError, match="parts for a crew"):
        crew.run(lambda i: None, [0, 1, 2])
    crew.close()


def test_a_rendezvous_after_abort_is_broken():
    meet = Rendezvous(2)
    meet.abort()
    with pytest.raises(Broken):
        meet.wait(1)


def test_a_models_threads_end_with_it(tmp_path):
    import gc

    from test_bench import SMALL

    from s2m_embedded import load_model
    from s2m_embedded.random_bundle import random_bundle

    def crew_threads():
        return sum(t.name == "s2m-crew" and t.is_alive() for t in threading.enumerate())

    path = random_bundle(tmp_path / "m.s2m.npz", SMALL)
    before = crew_threads()
    model = load_model(path, threads=3, parallel="threads")
    assert crew_threads() == before + 2
    del model
    gc.collect()
    for _ in range(100):
        if crew_threads() == before:
            break
        threading.Event().wait(0.01)
    assert crew_threads() == before
