"""Smoke test of an installed torchrl-annopref (from its wheel), run outside the source tree.

    python scripts/wheel_smoke.py --source-tree PATH   # PATH: the checkout, which must not be imported

Checks what only an installed package can get wrong: a module or a data file left out of the wheel.
1. ``torchrl_annopref`` comes from site-packages, not from the checkout; ``py.typed`` is installed; the
   checkout's own packages (``recipes``, ``benchmarks``: setup.py) are not among the wheel's files.
2. Every module of the package imports, and every name of every ``__all__`` resolves.
3. One feedback round on Pendulum-v1: a random policy's episodes, 8 queries labelled by a scripted
   teacher, marked by the ground-truth oracle, stored and learned from.
4. The labelling app serves its page and static files (starlette's TestClient), byte for byte the
   installed files.
Prints one line per check; exits non-zero at the first failure.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
import tempfile
import time
from importlib import metadata
from pathlib import Path


def check_installed(source_tree: Path) -> Path:
    import torchrl_annopref

    package = Path(torchrl_annopref.__file__).resolve().parent
    if source_tree.resolve() in package.parents:
        raise SystemExit(f"torchrl_annopref was imported from the source tree ({package}), not from the wheel.")
    if not (package / "py.typed").is_file():
        raise SystemExit(f"py.typed is missing from {package}: check [tool.setuptools.package-data].")
    # By the wheel's own file list: torchrl's wheel installs a top-level ``benchmarks`` folder of its own.
    shipped = sorted({f.parts[0] for f in metadata.files("torchrl-annopref") or []} & {"recipes", "benchmarks"})
    if shipped:
        raise SystemExit(f"the wheel installed {shipped}: they are the checkout's packages (setup.py keeps them out).")
    print(f"ok  installed at {package}, without the checkout's recipes and benchmarks")
    return package


def check_imports() -> int:
    import torchrl_annopref

    names = [torchrl_annopref.__name__]
    names += [m.name for m in pkgutil.walk_packages(torchrl_annopref.__path__, prefix="torchrl_annopref.")]
    public = 0
    for name in names:
        module = importlib.import_module(name)
        for attr in getattr(module, "__all__", ()):
            getattr(module, attr)  # an __all__ entry that is not there raises here
            public += 1
    print(f"ok  {len(names)} modules import, {public} __all__ entries resolve")
    return len(names)


def check_feedback_round(workdir: Path) -> None:
    import torch
    from torchrl.envs import GymEnv, TransformedEnv

    from torchrl_annopref import (
        AnnotatedPreferenceLoss,
        GroundTruthOracle,
        PreferenceBuffer,
        RewardModelEnsemble,
        RewardModelTransform,
        ScriptedTeacher,
        TrajectoryBuffer,
        sample_queries,
        train_reward_model,
    )

    torch.manual_seed(0)
    env = GymEnv("Pendulum-v1")
    obs_dim, act_dim = env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1]
    ensemble = RewardModelEnsemble(obs_dim, act_dim, num_cells=32, depth=2, seed=0)
    env = TransformedEnv(env, RewardModelTransform(ensemble))
    env.set_seed(0)
    episodes = TrajectoryBuffer(max_episodes=10, segment_length=25, reward_key=("next", "env_reward"), seed=0)
    episodes.extend(env.rollout(400, break_when_any_done=False))
    queries = sample_queries(episodes, ensemble, 8, "uniform")
    buffer = PreferenceBuffer(capacity=50, path=workdir / "labels")
    buffer.extend(GroundTruthOracle(seed=0)(ScriptedTeacher.from_preset("oracle", seed=0)(queries)))
    loss = AnnotatedPreferenceLoss(ensemble, explanation="contribution", structural_coef=0.0)
    history = train_reward_model(loss, buffer, max_epochs=3)
    reloaded = PreferenceBuffer(capacity=50, path=workdir / "labels")
    if len(buffer) != 8 or len(reloaded) != 8 or not history:
        raise SystemExit(f"the feedback round stored {len(buffer)} labels ({len(reloaded)} reloaded), expected 8.")
    print(
        f"ok  one feedback round on Pendulum-v1: 8 labels stored and reloaded, "
        f"training accuracy {history[-1]['preference_accuracy']:.2f} after {len(history)} epochs"
    )


def check_app(package: Path, workdir: Path) -> None:
    from fastapi.testclient import TestClient

    from torchrl_annopref.human import create_app

    def no_frames(render_info, segment):
        return iter(())

    app = create_app(workdir / "run", renderer=no_frames, start_renderer=False)
    static = package / "human" / "static"
    with TestClient(app) as client:
        page = client.get("/")
        if page.status_code != 200 or page.text != (static / "index.html").read_text(encoding="utf-8"):
            raise SystemExit(f"GET / answered {page.status_code}, not the installed index.html.")
        for name in ("app.js", "app.css"):
            response = client.get(f"/static/{name}")
            if response.status_code != 200 or response.text != (static / name).read_text(encoding="utf-8"):
                raise SystemExit(f"GET /static/{name} answered {response.status_code}, not the installed file.")
    print("ok  the labelling app serves index.html, app.js and app.css")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--source-tree", type=Path, required=True, help="the checkout, which must not be imported")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    package = check_installed(args.source_tree)
    check_imports()
    with tempfile.TemporaryDirectory() as tmp:
        check_feedback_round(Path(tmp))
        check_app(package, Path(tmp))
    print(f"wheel smoke test passed in {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
