import pytest
import torch
from tensordict import TensorDict


def make_queries(n, T=6, obs_dim=4, act_dim=2, *, seed=0, annotated=True, env_reward=False):
    """Random labelled queries in the PreferenceBuffer layout."""
    g = torch.Generator().manual_seed(seed)
    td = TensorDict(
        {
            "preference": torch.tensor([0.0, 1.0, 0.5])[torch.randint(3, (n,), generator=g)],
            "annotated": torch.full((n,), annotated),
        },
        batch_size=[n],
    )
    for seg in ("segment_0", "segment_1"):
        td[seg, "observation"] = torch.randn(n, T, obs_dim, generator=g)
        td[seg, "action"] = torch.randn(n, T, act_dim, generator=g)
        td[seg, "explanation"] = torch.rand(n, T, generator=g) < 0.3
        if env_reward:
            td[seg, "env_reward"] = torch.randn(n, T, generator=g)
    return td


@pytest.fixture
def queries():
    return make_queries(8)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
