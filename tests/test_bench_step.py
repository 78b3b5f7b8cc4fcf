"""benchmarks/bench_step.py: its exclusive clock gives each part its own time, nested calls taken out."""

from __future__ import annotations

import pytest

from benchmarks import bench_step


class FakeClock:
    """``time.process_time`` that moves only when told to."""

    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def clock(monkeypatch):
    fake = FakeClock()
    monkeypatch.setattr(bench_step.time, "process_time", fake)
    return fake


def test_nested_calls_are_taken_out_of_the_outer_part(clock):
    class Env:
        def physics(self):
            clock.now += 2.0

        def step(self):
            clock.now += 1.0
            self.physics()
            self.physics()
            clock.now += 0.5

    class Loop:
        def iterate(self, env):
            for _ in range(3):
                clock.now += 0.25
                env.step()
                yield None

    timer = bench_step.ExclusiveClock()
    timer.wrap(Env, "physics", "physics")
    timer.wrap(Env, "step", "wrapper")
    timer.wrap_iterator(Loop, "iterate", "collector")
    assert len(list(Loop().iterate(Env()))) == 3
    assert timer.seconds == {"physics": 12.0, "wrapper": 4.5, "collector": 0.75}
    assert timer.calls == {"physics": 6, "wrapper": 3, "collector": 3}
    assert sum(timer.seconds.values()) == clock.now  # every second counted once


def test_a_raising_call_is_still_counted_and_leaves_the_clock_balanced(clock):
    class Part:
        def fail(self):
            clock.now += 1.0
            raise ValueError("boom")

        def outer(self):
            clock.now += 1.0
            try:
                self.fail()
            except ValueError:
                pass

    timer = bench_step.ExclusiveClock()
    timer.wrap(Part, "fail", "inner")
    timer.wrap(Part, "outer", "outer")
    Part().outer()
    assert timer.seconds == {"inner": 1.0, "outer": 1.0}
    assert timer._inner == []
