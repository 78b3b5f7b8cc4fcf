"""The reward-learning benchmark: is a label worth more with step marks, and do the marks matter?

    python recipes/reward_benchmark.py                     # the default grid: 8.5 min on 2 quiet CPU cores
    python recipes/reward_benchmark.py --grid smoke        # a minute: one task, two seeds
    python recipes/reward_benchmark.py --grid full         # paper-sized reward models, 10 seeds (hours)
    python recipes/reward_benchmark.py --report-only       # tables and figure from an existing results.csv

Each task has a fixed trajectory set (``recipes/data/reward_benchmark/TASK.pt``, every
transition of a 10k-step SAC run on the true reward, made by ``recipes/reward_dataset.py``),
so its returns span a random policy's to a partly trained one's. Its episodes are split
alternately in two halves. A run (task, teacher, condition, seed) draws segment pairs of 50
steps uniformly from the first half, has a B-Pref teacher label them and an explanation
oracle mark steps, and adds them in rounds up to each label budget; after every round the
reward model is trained as the recipe trains it (the library's round parts, ``LabellingStep``
and ``RewardTrainer``; not reset between rounds) and scored on the other half: **held-out
preference accuracy** (2000 fixed pairs, against the true segment returns, exact ties left
out) and the **per-step correlation**
(Pearson) of the learned with the true reward over every held-out step. The same seed gives
every condition the same queries, labels, marks' counts and initial weights, so differences
between conditions are paired.

Conditions: the PEBBLE loss, the two controls (structural-only; random marks, as many per
segment as the oracle gives) and the explanation-loss variants, each with oracle marks and
with random marks. Writes ``results.csv`` (one row per run and budget), ``results.md``
(tables with stratified-bootstrap 95% intervals and plain verdicts) and
``reward_benchmark.png`` (both scores against the number of labels) into ``--out``.
"""

from __future__ import annotations

import argparse
import csv
import multiprocessing
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from omegaconf import OmegaConf
from tensordict import TensorDict

from recipes.envs import max_episode_steps
from recipes.reward_dataset import load_trajectories
from recipes.reward_learning import build_oracle
from recipes.reward_report import read_rows, write_report
from torchrl_annopref import (
    AnnotatedPreferenceLoss,
    PreferenceBuffer,
    RewardModelEnsemble,
    ScriptedTeacher,
    TrajectoryBuffer,
)
from torchrl_annopref.hooks import LabellingStep, RewardTrainer
from torchrl_annopref.teachers import PRESETS, MarkRestrictions

DATA = Path(__file__).resolve().parent / "data" / "reward_benchmark"
SEGMENT_LENGTH = 50
TEST_PAIRS = 2000
TEST_SEED = 12345  # the held-out pairs are the same for every run of a task


# -- what is compared -------------------------------------------------------------------
@dataclass(frozen=True)
class Condition:
    """A reward loss (options of AnnotatedPreferenceLoss on top of the grid's) and the marks it gets.

    marks: ``none`` (no step is marked), ``oracle`` (the ground-truth oracle: the 10% of steps
    whose true reward most separates the pair), ``random`` (the oracle's count per segment, at
    random steps), ``humanlike`` (the oracle's choice as a person would mark it: at most two
    contiguous spans, each chosen step missed with probability 0.2, a stray mark on 2% of the
    others) or ``ig`` (Integrated Gradients of the task's expert critic).
    """

    loss: dict = field(default_factory=dict)
    marks: str = "oracle"


PEBBLE = {"annotation_coef": 0.0, "structural_coef": 0.0}
STANDARDIZED = {"logits": "standardized"}
CONTRIBUTION = {"explanation": "contribution", "structural_coef": 0.0}
CONDITIONS = {
    "pebble": Condition(PEBBLE, "none"),
    "structural_only": Condition({"annotation_coef": 0.0, "structural_scope": "all"}, "none"),
    "paper": Condition({}),
    "paper+random": Condition({}, "random"),
    "standardized": Condition(STANDARDIZED),
    "standardized+random": Condition(STANDARDIZED, "random"),
    "contribution": Condition(CONTRIBUTION),
    "contribution+random": Condition(CONTRIBUTION, "random"),
}
ABLATIONS = {  # the costliest first
    "paper smoothgrad K=16": Condition({"saliency": "smoothgrad", "smoothgrad_samples": 16}),
    "paper integrated_gradients": Condition({"saliency": "integrated_gradients", "ig_steps": 8}),
    "paper a1=0.1": Condition({"annotation_coef": 0.1}),
    "paper a1=1": Condition({"annotation_coef": 1.0}),
    "paper a2=0": Condition({"structural_coef": 0.0}),
    "paper a2=0.5": Condition({"structural_coef": 0.5}),
    "paper smoothgrad K=1": Condition({"saliency": "smoothgrad", "smoothgrad_samples": 1}),
    "paper humanlike marks": Condition({}, "humanlike"),
    "contribution humanlike marks": Condition(CONTRIBUTION, "humanlike"),
    "paper ig-oracle marks": Condition({}, "ig"),
    "standardized ig-oracle marks": Condition(STANDARDIZED, "ig"),
    "contribution ig-oracle marks": Condition(CONTRIBUTION, "ig"),
    "contribution a1=1": Condition({**CONTRIBUTION, "annotation_coef": 1.0}),
    "contribution a2=0.1": Condition({**CONTRIBUTION, "structural_coef": 0.1}),
}
ALL_CONDITIONS = {**CONDITIONS, **ABLATIONS}
TEACHERS = tuple(PRESETS)  # B-Pref's, "oracle" first
TEACHER_CONDITIONS = ("pebble", "paper", "contribution")


@dataclass
class Grid:
    """Which runs to make, and the reward model every run trains."""

    tasks: list[str]
    seeds: int
    budgets: list[int]
    conditions: list[str]
    teachers: list[str] = field(default_factory=lambda: ["oracle"])
    teacher_conditions: list[str] = field(default_factory=list)
    teacher_seeds: int = 0
    ablations: list[str] = field(default_factory=list)
    ablation_task: str = "walker-walk"
    ablation_budgets: list[int] = field(default_factory=list)
    members: int = 1
    hidden: int = 64
    depth: int = 2
    saliency: str = "gradient"
    steps_per_round: int = 50
    fixed_updates: bool = False  # True: exactly steps_per_round updates a round; False: until 97% or about that many

    def use_paper_model(self) -> None:
        """The paper's reward model (3 members of 3x300) instead of the grid's."""
        self.members, self.hidden, self.depth = 3, 300, 3


TASKS = ["walker-walk", "cheetah-run", "cartpole-swingup"]
BUDGETS = [25, 100, 300, 700]
#: The report's order of its tables' rows (``recipes/reward_report.py``).
REPORT_ORDER = {
    "conditions": list(CONDITIONS),
    "ablations": list(ABLATIONS),
    "tasks": TASKS,
    "teachers": TEACHERS,
    "teacher_conditions": TEACHER_CONDITIONS,
}
GRIDS = {
    "smoke": Grid(
        tasks=["walker-walk"],
        seeds=2,
        budgets=[25, 50],
        conditions=["pebble", "structural_only", "paper", "contribution"],
    ),
    "default": Grid(
        tasks=TASKS,
        seeds=5,
        budgets=BUDGETS,
        conditions=list(CONDITIONS),
        teachers=list(TEACHERS[1:]),
        teacher_conditions=list(TEACHER_CONDITIONS),
        teacher_seeds=3,
        ablations=list(ABLATIONS),
        ablation_budgets=[25, 100],
    ),
    # The RL benchmark's tasks and conditions, to run under either training protocol and model size.
    "protocol": Grid(
        tasks=["walker-walk", "cheetah-run"],
        seeds=5,
        budgets=[25, 50, 100, 300],
        conditions=["pebble", "paper", "contribution", "contribution+random"],
        ablations=["contribution a1=1"],
        ablation_budgets=[25, 50, 100, 300],
    ),
    "full": Grid(
        tasks=TASKS,
        seeds=10,
        budgets=BUDGETS,
        conditions=list(CONDITIONS),
        teachers=list(TEACHERS[1:]),
        teacher_conditions=list(TEACHER_CONDITIONS),
        teacher_seeds=10,
        ablations=list(ABLATIONS),
        ablation_budgets=BUDGETS,
        members=3,
        hidden=300,
        depth=3,
        saliency="smoothgrad",
    ),
}


@dataclass(frozen=True)
class Job:
    task: str
    teacher: str
    condition: str
    seed: int
    budgets: tuple[int, ...]


def jobs(grid: Grid) -> list[Job]:
    """Every run of the grid: the ablations (the costliest first, so two workers finish together),
    the conditions under the oracle teacher, then the other teachers."""
    out = []
    if grid.ablation_task in grid.tasks:
        out += [
            Job(grid.ablation_task, "oracle", c, s, tuple(grid.ablation_budgets))
            for c in grid.ablations
            for s in range(grid.seeds)
        ]
    out += [
        Job(t, "oracle", c, s, tuple(grid.budgets))
        for t in grid.tasks
        for c in grid.conditions
        for s in range(grid.seeds)
    ]
    out += [
        Job(t, teacher, c, s, tuple(grid.budgets))
        for t in grid.tasks
        for teacher in grid.teachers
        if teacher != "oracle"
        for c in grid.teacher_conditions
        for s in range(grid.teacher_seeds)
    ]
    return out


# -- one task's data ---------------------------------------------------------------------
def trajectory_path(task: str) -> Path:
    """``DATA/TASK.pt``; raises if the task has no trajectory set."""
    path = DATA / f"{task}.pt"
    if not path.exists():
        raise FileNotFoundError(f"no trajectory set for {task!r}: {path} (make one with recipes/reward_dataset.py).")
    return path


@dataclass
class TaskData:
    """A task's trajectory set split in two: queries come from ``train``, scores from ``test``."""

    env: dict
    train: TensorDict  # transitions of the even episodes
    test_pairs: TensorDict  # [TEST_PAIRS] segment pairs from the odd episodes
    test_steps: TensorDict  # every step of the odd episodes
    mean_episode_return: float  # of the training half: the teacher's margin

    @classmethod
    def load(cls, task: str) -> TaskData:
        """The task's shipped trajectory set, ``DATA/TASK.pt``."""
        return cls.from_transitions(*load_trajectories(trajectory_path(task)))

    @classmethod
    def from_transitions(cls, transitions: TensorDict, env: dict) -> TaskData:
        """Splits ``transitions`` [N] (the layout of :func:`load_trajectories`) by alternate episodes."""
        done = transitions["next", "done"].reshape(-1)
        episode = torch.cumsum(done, 0) - done.long()  # the episode index of every step
        train, test = transitions[episode % 2 == 0], transitions[episode % 2 == 1]
        # Each held-out pair carries the indices of its steps, so scoring needs the model on the steps only.
        test.set("step_index", torch.arange(test.batch_size[0]))
        test_buffer = TrajectoryBuffer(1000, SEGMENT_LENGTH, seed=TEST_SEED, extra_keys=["step_index"])
        test_buffer.extend(test)
        train_buffer = TrajectoryBuffer(1000, SEGMENT_LENGTH)
        train_buffer.extend(train)
        return cls(env, train, test_buffer.sample(TEST_PAIRS), test, float(train_buffer.episode_returns().mean()))


# -- one run ------------------------------------------------------------------------------
#: ``Condition.marks``: the library's oracle kind and its restrictions.
MARKS = {
    "none": ("none", None),
    "oracle": ("ground_truth", MarkRestrictions(fraction=0.1)),
    "random": ("random", MarkRestrictions(fraction=0.1)),
    "humanlike": ("ground_truth", MarkRestrictions(fraction=0.1, num_spans=2, miss_prob=0.2, stray_prob=0.02)),
    "ig": ("ig", MarkRestrictions(fraction=0.1)),
}


def scores(ensemble: RewardModelEnsemble, task: TaskData) -> tuple[float, float, float]:
    """(held-out preference accuracy, per-step Pearson correlation of learned and true reward,
    the learned reward's scale: its standard deviation over the held-out steps)."""
    pairs, steps = task.test_pairs, task.test_steps
    with torch.no_grad():
        r = ensemble.mean_reward(steps["observation"], steps["action"])  # [S]
    true_steps = steps["next", "reward"].reshape(-1)
    index = torch.stack([pairs["segment_0", "step_index"], pairs["segment_1", "step_index"]], 1)  # [P, 2, T]
    learned, true = r[index].sum(-1), true_steps[index].sum(-1)  # [P, 2]
    decisive = true[:, 0] != true[:, 1]
    accuracy = ((learned[:, 1] > learned[:, 0]) == (true[:, 1] > true[:, 0]))[decisive].float().mean()
    x = torch.stack([r, true_steps])
    # A constant learned reward carries no information: correlation 0 rather than NaN.
    correlation = 0.0 if x[0].std() == 0 else float(torch.corrcoef(x)[0, 1])
    return float(accuracy), correlation, float(r.std())


def run_job(job: Job, grid: Grid, task: TaskData, labeller=None) -> list[dict]:
    """Trains one reward model through the job's budgets; one row of scores per budget.

    A budget is one feedback round of the library's parts, as the recipe's
    :class:`~torchrl_annopref.PreferenceFeedback` runs them: a
    :class:`~torchrl_annopref.hooks.LabellingStep` asked again until the buffer holds the budget
    (the skip teacher drops some pairs), then a :class:`~torchrl_annopref.hooks.RewardTrainer`
    round by :func:`training_rule`.

    ``labeller(labelled, ensemble) -> labelled``, if given, stands for the person who gives the final
    marks: it is called on every batch of marked labels, with the reward model as trained so far,
    before they are stored (``benchmarks/bench_assisted_marking.py``). Without one nothing changes.
    """
    condition = ALL_CONDITIONS[job.condition]
    obs_dim, act_dim = task.train["observation"].shape[-1], task.train["action"].shape[-1]
    buffer = PreferenceBuffer(max(job.budgets))
    ensemble = RewardModelEnsemble(
        obs_dim, act_dim, num_members=grid.members, num_cells=grid.hidden, depth=grid.depth, seed=job.seed
    )
    labelling = job_labelling(job, task, ensemble, buffer, labeller)
    generator = torch.Generator().manual_seed(job.seed)  # the loss's noise and the minibatch order
    loss = AnnotatedPreferenceLoss(ensemble, **{"saliency": grid.saliency, **condition.loss}, generator=generator)
    trainer = RewardTrainer(loss, generator=generator, **training_rule(grid))
    rows, start = [], time.perf_counter()
    for round_index, budget in enumerate(job.budgets):
        for _ in range(100):  # the skip teacher drops some pairs: ask again until the budget is met
            if len(buffer) >= budget:
                break
            labelling(budget - len(buffer), round_index)
        trainer(buffer)
        accuracy, correlation, reward_scale = scores(ensemble, task)
        rows.append(
            {
                "task": job.task,
                "teacher": job.teacher,
                "condition": job.condition,
                "seed": job.seed,
                "labels": len(buffer),
                "accuracy": accuracy,
                "correlation": correlation,
                "reward_scale": reward_scale,
                "seconds": time.perf_counter() - start,
            }
        )
    return rows


def job_labelling(job: Job, task: TaskData, ensemble, buffer: PreferenceBuffer, labeller=None) -> LabellingStep:
    """The job's labelling: uniform draws from the task's training half, the job's B-Pref teacher (its
    thresholds set once, from the training half's mean return), the condition's marks, then ``labeller``."""
    obs_dim, act_dim = task.train["observation"].shape[-1], task.train["action"].shape[-1]
    queries = TrajectoryBuffer(1000, SEGMENT_LENGTH, seed=job.seed)
    queries.extend(task.train)
    teacher = ScriptedTeacher.from_preset(job.teacher, seed=job.seed)
    env_cfg = OmegaConf.create({"backend": "dm_control", **task.env})  # the benchmark's tasks are DMC's
    teacher.update_thresholds(task.mean_episode_return, SEGMENT_LENGTH, max_episode_steps(env_cfg))
    kind, restrictions = MARKS[ALL_CONDITIONS[job.condition].marks]
    oracle = build_oracle(
        kind,
        restrictions,
        seed=job.seed,
        random_marks_seed=job.seed + 1,
        expert_path=DATA / f"{task.env['name']}_expert.pt",
        obs_dim=obs_dim,
        act_dim=act_dim,
        env_name=task.env["name"],
    )
    marks = oracle
    if labeller is not None:  # the person's final marks, over the oracle's

        def marks_then_labeller(labelled):
            return labeller(labelled if oracle is None else oracle(labelled), ensemble)

        marks = marks_then_labeller
    return LabellingStep(queries, ensemble, teacher, buffer, oracle=marks, selection="uniform", update_thresholds=False)


def training_rule(grid: Grid) -> dict:
    """The :class:`~torchrl_annopref.hooks.RewardTrainer` rule of the grid: ``fixed_updates``, exactly
    ``steps_per_round`` updates a round; else whole epochs of about that many updates in all, stopped after
    the first epoch at 97% training accuracy."""
    if grid.fixed_updates:
        return {"max_epochs": grid.steps_per_round, "target_accuracy": None, "max_updates": grid.steps_per_round}
    return {"updates_per_round": grid.steps_per_round}


_WORKER: dict = {}


def _init_worker(grid: Grid) -> None:
    torch.set_num_threads(1)  # one run per core: faster than two threads per run at these sizes
    _WORKER["grid"], _WORKER["tasks"] = grid, {}


def _run_in_worker(job: Job) -> list[dict]:
    tasks = _WORKER["tasks"]
    if job.task not in tasks:
        tasks[job.task] = TaskData.load(job.task)
    return run_job(job, _WORKER["grid"], tasks[job.task])


FIELDS = ["task", "teacher", "condition", "seed", "labels", "accuracy", "correlation", "reward_scale", "seconds"]


def run_grid(grid: Grid, out: Path, workers: int, resume: bool = False) -> list[dict]:
    """Runs every job (``workers`` processes), appending rows to ``out/results.csv`` as jobs finish.

    ``resume``: keep the rows already in ``out/results.csv`` and run only the jobs that have none
    (a job's rows are written together, so a job is either there whole or not at all).
    """
    todo = jobs(grid)
    for task in {j.task for j in todo}:
        trajectory_path(task)  # fail before starting anything; the workers load the data themselves
    out.mkdir(parents=True, exist_ok=True)
    path = out / "results.csv"
    rows = read_rows(path) if resume and path.exists() else []
    done = {(r["task"], r["teacher"], r["condition"], r["seed"]) for r in rows}
    todo = [j for j in todo if (j.task, j.teacher, j.condition, j.seed) not in done]
    with path.open("a" if rows else "w", newline="") as f:
        writer = csv.DictWriter(f, FIELDS)
        if not rows:
            writer.writeheader()
        start = time.perf_counter()
        with multiprocessing.get_context("spawn").Pool(workers, _init_worker, (grid,)) as pool:
            for i, job_rows in enumerate(pool.imap_unordered(_run_in_worker, todo), 1):
                writer.writerows(job_rows)
                f.flush()
                rows += job_rows
                last = job_rows[-1]
                print(
                    f"[{i}/{len(todo)} {time.perf_counter() - start:6.0f}s] {last['task']} {last['teacher']} "
                    f"{last['condition']} seed {last['seed']}: accuracy {last['accuracy']:.3f}, "
                    f"correlation {last['correlation']:.3f} at {last['labels']} labels",
                    flush=True,
                )
    return rows


def _results_of(command: str) -> list[str]:
    """The arguments of a benchmark command that decide its results (not ``--workers``)."""
    words = command.replace("--workers=", "--workers ").split()
    return [w for i, w in enumerate(words) if w != "--workers" and (i == 0 or words[i - 1] != "--workers")]


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--grid", choices=sorted(GRIDS), default="default")
    parser.add_argument("--tasks", nargs="+", help="override the grid's tasks")
    parser.add_argument("--seeds", type=int, help="override the grid's seeds")
    parser.add_argument("--workers", type=int, default=2, help="parallel runs (one thread each). Default 2")
    parser.add_argument("--paper-model", action="store_true", help="the paper's reward model (3 x 300 x 3)")
    parser.add_argument(
        "--fixed-updates",
        action="store_true",
        help="exactly 50 updates a round instead of until 97%% training accuracy",
    )
    parser.add_argument("--out", type=Path, default=Path("results/reward_benchmark"))
    parser.add_argument("--report-only", action="store_true", help="rewrite the report from OUT/results.csv")
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue the grid in OUT: keep its rows, run the jobs that have none (same command)",
    )
    args = parser.parse_args(argv)
    grid = GRIDS[args.grid]
    if args.tasks:
        unknown = [t for t in args.tasks if not (DATA / f"{t}.pt").exists()]
        if unknown:
            parser.error(
                f"no trajectory set for {unknown} in {DATA}; available: {sorted(p.stem for p in DATA.glob('*-*.pt') if not p.stem.endswith('_expert'))}"
            )
        grid.tasks = args.tasks
    if args.seeds:
        grid.seeds = args.seeds
    if args.paper_model:
        grid.use_paper_model()
    grid.fixed_updates = args.fixed_updates
    # The report names the command that made results.csv, also when it is rewritten with --report-only.
    command_file = args.out / "command.txt"
    if args.report_only:
        rows = read_rows(args.out / "results.csv")
        command = command_file.read_text() if command_file.exists() else "(unknown)"
    else:
        given = [a for a in (argv if argv is not None else sys.argv[1:]) if a != "--resume"]
        command = " ".join(["python recipes/reward_benchmark.py", *given])
        if args.resume and command_file.exists() and _results_of(command_file.read_text()) != _results_of(command):
            parser.error(f"--resume: {args.out} holds the results of `{command_file.read_text()}`, not of `{command}`")
        args.out.mkdir(parents=True, exist_ok=True)
        command_file.write_text(command)
        rows = run_grid(grid, args.out, args.workers, resume=args.resume)
    write_report(rows, args.out, command, **REPORT_ORDER)
    print(f"wrote {args.out / 'results.md'} and {args.out / 'reward_benchmark.png'}")


if __name__ == "__main__":
    main()
