"""benchmarks/bench_step.py: its exclusive clock gives each part its own time, nested calls taken out; the
update's matmuls replayed alone are its own."""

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


def test_the_replayed_matmuls_are_the_updates_own_and_carry_all_its_flops():
    """The ``floor`` loop of bench_recipe.py and ``--flops`` time the update's matmuls replayed alone: the replay
    must run the same ops at the same shapes and strides, and hold every FLOP the counter finds in the update."""
    from benchmarks._common import quick_config, random_batch
    from benchmarks._op_breakdown import count_flops, record_matmuls, replay_matmuls
    from recipes.envs import env_dims, make_base_env
    from recipes.sac_agent import SACAgent

    cfg = quick_config(
        2000, 1000, "method=sac", "optim.compile=false", "network.num_cells=[24,24]", "optim.batch_size=8"
    )
    obs_dim, act_dim = env_dims(cfg.env)
    env = make_base_env(cfg.env)
    agent = SACAgent(obs_dim, act_dim, env.action_spec, cfg)
    env.close()
    batch = random_batch(8, obs_dim, act_dim, seed=0)
    calls = record_matmuls(lambda: agent.update(batch))
    assert len(calls) >= 20 and {name for name, _ in calls} <= {"mm", "addmm", "bmm", "baddbmm"}
    replay = replay_matmuls(calls)
    assert record_matmuls(replay) == calls
    assert count_flops(replay)[0] == count_flops(lambda: agent.update(batch))[0] > 0
