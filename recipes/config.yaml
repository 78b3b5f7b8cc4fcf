# Annotated PEBBLE on TorchRL SAC. The defaults are the paper's experiment (docs/reproducing.md lists them).
# `python recipes/sac_annopref.py preset=quick` is the 10-minute CPU demo (recipes/preset/quick.yaml).
defaults:
  - _self_
  - preset: null
  - method: annopref      # annopref | pebble | sac (sac: the true reward, an upper reference); recipes/method/*.yaml
                          # sets `method` and what it implies (pebble: no marks, no annotation or structural term)

seed: 0                   # network, replay and label seed
threads: null             # torch CPU threads; null: torch's default (1 helps on a shared 2-core CPU)
device: auto              # auto (CUDA where present, else CPU) | cpu | cuda | cuda:N: networks, replay storage, reward model, env tensors
keep_freed_memory: true   # glibc keeps freed memory for reuse instead of unmapping it (docs/benchmarks.md)
run_dir: runs/${env.name}/${method}/seed${seed}
resume: false             # true: continue the run in run_dir from its checkpoint; auto: continue if there is one
expert_out: ${run_dir}/expert.pt  # where recipes/train_expert.py writes the expert

env:
  backend: dm_control     # dm_control | gym
  name: walker-walk       # dm_control: domain-task; gym: a gymnasium id (e.g. Walker2d-v5)
  frame_skip: 1
  num_envs: 1             # copies of the task stepped together; >1 needs collector.frames_per_batch a multiple of it
  batched: parallel       # num_envs > 1: parallel (TorchRL ParallelEnv, a process each) | serial (SerialEnv, one process)
  reward_in_workers: false  # num_envs > 1: the learned reward computed in each copy's worker, not once outside the batched env
  seed: 1000              # training env seed, separate from the network seed (the paper)
  eval_seed: 2000         # the evaluation env is seeded separately
  score_max: 1000         # normalised score = return / score_max (DMC: 1000); null: none

collector:
  total_frames: 2_000_000
  frames_per_batch: 1     # env steps (over all envs) between update bursts (PEBBLE: 1, i.e. env.num_envs)
  init_random_frames: 1000    # PEBBLE's num_seed_steps: uniform random actions
  unsup_frames: 9000      # PEBBLE's num_unsup_steps: state-entropy pre-training

network:
  num_cells: [1024, 1024] # PEBBLE's SAC for DMC: 2 hidden layers of 1024

optim:
  utd_ratio: 1
  batch_size: 512
  lr: 3.0e-4
  alpha_lr: 3.0e-4
  alpha_init: 0.1         # PEBBLE's init_temperature
  gamma: 0.99
  tau: 0.005
  fast_update: true       # SACLoss's maths without its TensorDict plumbing + fused Adam: the same update, less overhead
  compile: false          # fast_update under torch.compile (needs a C++ compiler on CPU); its own random stream
  compile_mode: default   # torch.compile mode: default | reduce-overhead (CUDA graphs on a GPU; as default on CPU)

replay_buffer:
  size: 1_000_000

pebble:
  knn_k: 5                # k of the k-NN state-entropy reward

reward:
  num_members: 3
  num_cells: 300
  depth: 3
  lr: 5.0e-4
  betas: [0.9, 0.9]
  weight_decay: 0.05
  batch_size: 32
  max_epochs: 50          # per round, or until 97% train accuracy (B-Pref's rule)
  target_accuracy: 0.97
  annotation_coef: 0.25   # alpha_1 (0, with structural_scope=all and feedback.oracle=none: the structural-only control)
  structural_coef: 0.1    # alpha_2
  smoothgrad_samples: 16
  smoothgrad_noise: 0.01
  label_smoothing: 0.1
  saliency: smoothgrad    # smoothgrad | gradient | integrated_gradients
  logits: raw             # raw (the paper) | standardized
  explanation: saliency   # saliency (the paper) | contribution (marks on the per-step learned reward)
  structural_scope: annotated  # annotated | all (all + annotation_coef=0: the structural-only control)
  standardize: false      # SAC sees the learned reward standardised over the replay buffer at every reward update

feedback:
  every: 20000
  per_round: 70
  max: 700
  segment_length: 50
  selection: disagreement # uniform | disagreement | entropy | predictive_entropy
  first_selection: uniform
  large_batch: 10
  max_episodes: 100       # recent episodes queries are drawn from
  teacher: oracle         # B-Pref preset: oracle | noisy | mistake | skip | equal | myopic; or human
  human:                  # teacher=human: people label in `python -m torchrl_annopref.human RUN_DIR`
    wait: true            # true: each round waits for its answers; false: train on, use labels as they come
    timeout: null         # seconds a round waits at most (null: no limit)
    min_labels: null      # a waiting round returns once this many new labels are in
    poll_interval: 1.0    # seconds between looks at the queue while waiting
    propose_marks: false  # from round 2 on, the reward model proposes the marks the page shows pre-marked
  oracle: auto            # explanations: auto (ig with expert_path, else ground_truth) | ground_truth | ig | random | none
  expert_path: null       # expert checkpoint from recipes/train_expert.py
  marks:
    fraction: 0.1
    max_marks: null
    num_spans: null
    miss_prob: 0.0
    stray_prob: 0.0

eval:
  every: 10000
  episodes: 5
  # The learned reward against the true one, at every feedback round and evaluation (learned methods):
  # per-step Pearson / Spearman over the replay buffer's last `transitions` transitions, and preference
  # accuracy on `pairs` segment pairs of the query pool that share no step with a labelled query.
  reward_quality:
    transitions: 10000
    pairs: 500

checkpoint:
  every: 10000            # at the first episode end after every this many steps

logger:
  backend: wandb          # wandb | csv (the metrics CSV in run_dir is always written)
  mode: offline           # wandb: offline works without account or network; online to sync
  project: torchrl-annopref
  log_every: 1000
  progress_bar: true

stop_after:               # test hooks that simulate a crash
  labels: null            # raise once this many labels are stored, before the reward update
  frames: null            # raise after this many env steps

hydra:
  run:
    dir: ${run_dir}
  job:
    chdir: false
