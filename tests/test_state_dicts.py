"""Every stateful component resumes from its standard ``state_dict()``: saved with ``torch.save``,
read back with ``torch.load(weights_only=True)`` and loaded into a fresh object (other seed), it
draws exactly what the original draws next; nested in another module too."""

from __future__ import annotations

import io

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from torchrl_annopref import ScriptedTeacher, TrajectoryBuffer
from torchrl_annopref.teachers import GroundTruthOracle, IntegratedGradientsOracle, MarkRestrictions, RandomMarks

NOISY = MarkRestrictions(fraction=0.3, miss_prob=0.3, stray_prob=0.2)  # draws from the generator


def through_disk(state):
    data = io.BytesIO()
    torch.save(state, data)
    data.seek(0)
    return torch.load(data, weights_only=True)


def queries(n=6, T=10, seed=0):
    g = torch.Generator().manual_seed(seed)
    td = TensorDict({"preference": torch.randint(2, (n,), generator=g).float()}, [n])
    for segment in ("segment_0", "segment_1"):
        td[segment, "observation"] = torch.randn(n, T, 3, generator=g)
        td[segment, "action"] = torch.randn(n, T, 2, generator=g)
        td[segment, "env_reward"] = torch.randn(n, T, generator=g)
    return td


def noisy_teacher(seed):
    teacher = ScriptedTeacher(beta=1.0, eps_mistake=0.2, eps_equal=0.1, seed=seed)
    teacher.update_thresholds(float(seed + 1), 10, 100)  # margins differ by seed: the load must restore it
    return teacher


def critic():
    return nn.Sequential(nn.Linear(5, 8), nn.Tanh(), nn.Linear(8, 1)).requires_grad_(False)


def marks(module, batch):
    out = module(batch)
    return torch.stack([out["segment_0", "explanation"], out["segment_1", "explanation"]])


COMPONENTS = {  # name: (make(seed), draw(component, batch))
    "scripted teacher": (noisy_teacher, lambda t, q: t(q)["preference"]),
    "ground-truth oracle": (lambda s: GroundTruthOracle(NOISY, annotation_prob=0.7, seed=s), marks),
    "ig oracle": (lambda s: IntegratedGradientsOracle(critic(), NOISY, n_steps=4, seed=s), marks),
    "random marks": (lambda s: RandomMarks(seed=s), lambda m, q: marks(m, GroundTruthOracle(seed=0)(q))),
    "oracle then random marks": (
        lambda s: nn.Sequential(GroundTruthOracle(NOISY, seed=s), RandomMarks(seed=s + 1)),
        marks,
    ),
}


@pytest.mark.parametrize("name", COMPONENTS)
def test_a_fresh_component_loaded_from_the_state_dict_draws_what_the_original_draws(name):
    make, draw = COMPONENTS[name]
    original = make(0)
    draw(original, queries(seed=1))  # moves the generator on
    resumed = make(7)
    resumed.load_state_dict(through_disk(original.state_dict()))
    for seed in (2, 3):
        assert torch.equal(draw(resumed, queries(seed=seed)), draw(original, queries(seed=seed)))


def test_components_inside_another_module_resume_from_its_state_dict():
    holder = nn.ModuleDict({"teacher": noisy_teacher(0), "oracle": GroundTruthOracle(NOISY, seed=0)})
    saved = through_disk(holder.state_dict())
    assert sorted(saved) == ["oracle._extra_state", "teacher._extra_state"]
    expected = [holder["teacher"](queries(seed=s))["preference"] for s in (2, 3)]
    resumed = nn.ModuleDict({"teacher": noisy_teacher(7), "oracle": GroundTruthOracle(NOISY, seed=7)})
    resumed.load_state_dict(saved)
    assert resumed["teacher"].margin == 0.1 and resumed["teacher"].thres_equal == pytest.approx(0.01)
    assert all(torch.equal(resumed["teacher"](queries(seed=s))["preference"], y) for s, y in zip((2, 3), expected))


def test_a_state_dict_without_the_generator_or_of_another_teacher_is_refused():
    with pytest.raises(RuntimeError, match="Missing key.*_extra_state"):
        GroundTruthOracle(seed=0).load_state_dict({})
    with pytest.raises(ValueError, match="the saved teacher had parameters"):
        ScriptedTeacher(beta=2.0, seed=0).load_state_dict(noisy_teacher(0).state_dict())


def test_the_trajectory_buffer_resumes_from_disk():
    done = (torch.arange(60) % 20 == 19).unsqueeze(-1)
    batch = TensorDict(
        {
            "observation": torch.randn(60, 3),
            "action": torch.randn(60, 2),
            "next": {"reward": torch.randn(60, 1), "done": done},
        },
        [60],
    )
    original = TrajectoryBuffer(10, 5, seed=0)
    original.extend(batch[:50])  # one episode still running
    original.sample(4)
    resumed = TrajectoryBuffer(10, 5, seed=7)
    resumed.load_state_dict(through_disk(original.state_dict()))
    original.extend(batch[50:])
    resumed.extend(batch[50:])
    assert [len(ep) for ep in resumed.episodes()] == [20, 20, 20]
    assert (resumed.sample(8) == original.sample(8)).all()
