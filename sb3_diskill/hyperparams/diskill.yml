# Di-SkilL (sb3_diskill.DiSkilL, policy "MPPolicy") in rl-zoo3's format: keys are env ids, values are the
# constructor arguments plus rl-zoo3's own keys (n_timesteps, ...). Used by
#   python -m sb3_diskill.train --algo diskill --env <id>
# Values are the paper's hyperparameter tables (appendix "Hyperparameters"); each entry names its table.
#
# Table row -> argument:
#   number components -> num_experts            number samples per component -> samples_per_expert
#   number samples from environment distribution -> context_batch_size
#   alpha / beta -> alpha / beta                hidden sizes expert / critic / context distr -> *_hidden_sizes
#   expert / critic activation, activation context distribution -> *_activation
#   lr policy / lr critic / lr context distribution -> learning_rate / critic_learning_rate / context_learning_rate
#   epochs / critic epochs / epochs context distribution -> expert_epochs / critic_epochs / context_epochs
#   mean bound / covariance bound / projection type / trust region coefficient
#     -> mean_bound / cov_bound / projection_type / trust_region_coeff
#   normalize advantages -> normalize_advantages
#   Not in the tables, from the released configs: baseline_window (norm_buffer_size; 1 unless stated).
#   Fixed in the code, not arguments: "batch size per component" = samples_per_expert (full-batch updates),
#   covariance type full, initialization orthogonal, optimizers adam, discount factor 1 (episodic returns).
#
# n_timesteps counts EPISODES (one black-box step = one episode): iterations x num_experts x samples_per_expert.
# The tables give no iteration counts; they are the authors' released runs (docs/FIDELITY.md, "The released
# runs' lengths": 4500 for TT-H, BPO, MG; 1400 for HJ). For TT and 5LR no count is known: 4500 iterations (as the other tasks) is assumed.
# Not normalised (no VecNormalize), one env (n_envs 1): the algorithm batches the episodes itself.
#
# Ablations on TT (paper section "ACL Benefits", also sb3_diskill.zoo.ABLATIONS), as command-line overrides of the
# diskill/TableTennis-v0 entry (same episode budget; -f keeps their logs apart):
#   Di-SkilL V2: python -m sb3_diskill.train --algo diskill --env diskill/TableTennis-v0 -f logs/diskill_v2 \
#                  -params curriculum:False beta:2000
#   Di-SkilL V3: python -m sb3_diskill.train --algo diskill --env diskill/TableTennis-v0 -f logs/diskill_v3 \
#                  -params curriculum:False beta:2000 samples_per_expert:260

# Table "Hyperparameters for Di-SkilL and BBRL on TT." (tab:hyperparams_ablation_bbrl_ours), column Di-SkilL.
diskill/TableTennis-v0:
  policy: MPPolicy
  n_timesteps: 1125000  # 4500 iterations (assumed, see above) x 5 x 50
  critic_activation: tanh
  critic_hidden_sizes: [8, 8]
  critic_learning_rate: 0.0003
  critic_epochs: 100
  context_activation: tanh
  context_epochs: 100
  context_hidden_sizes: [16, 16]
  context_learning_rate: 0.0001
  context_batch_size: 5000
  samples_per_expert: 50
  normalize_advantages: true
  expert_activation: tanh
  expert_epochs: 100
  expert_hidden_sizes: [64]
  learning_rate: 0.0003
  alpha: 0.001
  beta: 4
  num_experts: 5
  cov_bound: 0.005
  mean_bound: 0.05
  projection_type: kl
  trust_region_coeff: 100

# Table "Hyperparameters for Di-SkilL, BBRL, LinDi-SkilL, and PPO on 5LR." (tab:Reacher_bbrl_ours), column Di-SkilL.
diskill/Reacher5L-v0:
  policy: MPPolicy
  n_timesteps: 1125000  # 4500 iterations (assumed, see above) x 10 x 25
  critic_activation: tanh
  critic_hidden_sizes: [32, 32]
  critic_learning_rate: 0.0003
  critic_epochs: 100
  context_activation: tanh
  context_epochs: 100
  context_hidden_sizes: [16, 16]
  context_learning_rate: 0.0001
  context_batch_size: 5000
  samples_per_expert: 25
  normalize_advantages: true
  expert_activation: tanh
  expert_epochs: 100
  expert_hidden_sizes: [32, 32]
  learning_rate: 0.0003
  alpha: 0.01
  beta: 8
  num_experts: 10
  cov_bound: 0.001
  mean_bound: 0.05
  projection_type: kl
  trust_region_coeff: 100

# Not from the paper: diskill/Reacher5LGoalSwitch-v0 is this project's task (issue 38, docs/REPLANNING.md),
# not the paper's. The 5LR entry's settings (tab:Reacher_bbrl_ours, column Di-SkilL). Open loop, as here, its
# success is capped near 56%; the replanning variant (python -m sb3_diskill.evaluate --algos diskill_replan,
# sb3_diskill.zoo.REPLANNING) runs this entry with env_kwargs replan: {plans: 4} added.
diskill/Reacher5LGoalSwitch-v0:
  policy: MPPolicy
  n_timesteps: 1125000  # the 5LR entry's budget
  critic_activation: tanh
  critic_hidden_sizes: [32, 32]
  critic_learning_rate: 0.0003
  critic_epochs: 100
  context_activation: tanh
  context_epochs: 100
  context_hidden_sizes: [16, 16]
  context_learning_rate: 0.0001
  context_batch_size: 5000
  samples_per_expert: 25
  normalize_advantages: true
  expert_activation: tanh
  expert_epochs: 100
  expert_hidden_sizes: [32, 32]
  learning_rate: 0.0003
  alpha: 0.01
  beta: 8
  num_experts: 10
  cov_bound: 0.001
  mean_bound: 0.05
  projection_type: kl
  trust_region_coeff: 100

# Not from the paper: diskill/BoxPushingObstacleGoalSwitch-v0 is this project's task (issue 38,
# docs/REPLANNING.md), not the paper's. The BPO entry's settings (tab:BoxP_bbrl_ours, column Di-SkilL). Open
# loop, as here, its success is capped at 50%; the replanning variant (python -m sb3_diskill.evaluate --algos
# diskill_replan, sb3_diskill.zoo.REPLANNING) runs this entry with env_kwargs replan: {plans: 4}
# added, i.e. every 25 of BPO's 100 steps: the turned goal is seen at the switch (0.5 s).
diskill/BoxPushingObstacleGoalSwitch-v0:
  policy: MPPolicy
  n_timesteps: 2250000  # the BPO entry's budget
  critic_activation: tanh
  critic_hidden_sizes: [32, 32]
  critic_learning_rate: 0.0003
  critic_epochs: 100
  context_activation: tanh
  context_epochs: 100
  context_hidden_sizes: [16, 16]
  context_learning_rate: 0.0001
  context_batch_size: 5000
  samples_per_expert: 50
  normalize_advantages: true
  expert_activation: tanh
  expert_epochs: 100
  expert_hidden_sizes: [64, 64]
  learning_rate: 0.0003
  alpha: 0.01
  beta: 64
  num_experts: 10
  cov_bound: 0.005
  mean_bound: 0.05
  projection_type: kl
  trust_region_coeff: 100

# Table "Hyperparameters for Di-SkilL, BBRL, and LinDi-SkilL for the Hard Table Tennis Task (TT-H)."
# (tab:hyperparams_extended_TT_bbrl_ours), column Di-SkilL. The released run agrees
# (ALRhub/di-skill diskill/configs/table_tennis.yml).
diskill/TableTennisHard-v0:
  policy: MPPolicy
  n_timesteps: 2250000  # 4500 iterations (released run) x 10 x 50
  critic_activation: tanh
  critic_hidden_sizes: [8, 8]
  critic_learning_rate: 0.0003
  critic_epochs: 100
  context_activation: tanh
  context_epochs: 100
  context_hidden_sizes: [16, 16]
  context_learning_rate: 0.0001
  context_batch_size: 5000
  samples_per_expert: 50
  normalize_advantages: true
  expert_activation: tanh
  expert_epochs: 100
  expert_hidden_sizes: [128]
  learning_rate: 0.0003
  alpha: 0.001
  beta: 0.5
  num_experts: 10
  cov_bound: 0.005
  mean_bound: 0.05
  projection_type: kl
  trust_region_coeff: 100

# Table "Hyperparameters for Di-SkilL, BBRL, and LinDi-SkilL for the Hopper Jump Task (HJ)."
# (tab:hyperparams_hopper_jump), column Di-SkilL.
diskill/HopperJump-v0:
  policy: MPPolicy
  n_timesteps: 336000  # 1400 iterations (released run) x 3 x 80
  critic_activation: tanh
  critic_hidden_sizes: [64, 64]
  critic_learning_rate: 0.0001
  critic_epochs: 100
  context_activation: tanh
  context_epochs: 100
  context_hidden_sizes: [16, 16]
  context_learning_rate: 0.0001
  context_batch_size: 1000
  samples_per_expert: 80  # released run: 100 per expert (1400 x 3 x 100 = 420000 episodes)
  normalize_advantages: true
  expert_activation: tanh
  expert_epochs: 100
  expert_hidden_sizes: [32, 32]
  learning_rate: 0.0003
  alpha: 0.01
  beta: 8
  num_experts: 3
  cov_bound: 0.005
  mean_bound: 0.05
  projection_type: kl
  trust_region_coeff: 100
  baseline_window: 10  # released HJ config: norm_buffer_size 10 (context reward baseline over 10 iterations)

# Table "Hyperparameters for Di-SkilL, BBRL, LinDi-SkilL, and PPO for Box Pushing Obstacle task (BPO)."
# (tab:BoxP_bbrl_ours), column Di-SkilL. The released run agrees
# (ALRhub/di-skill diskill/configs/box_pushing.yml).
diskill/BoxPushingObstacle-v0:
  policy: MPPolicy
  n_timesteps: 2250000  # 4500 iterations (released run) x 10 x 50
  critic_activation: tanh
  critic_hidden_sizes: [32, 32]
  critic_learning_rate: 0.0003
  critic_epochs: 100
  context_activation: tanh
  context_epochs: 100
  context_hidden_sizes: [16, 16]
  context_learning_rate: 0.0001
  context_batch_size: 5000
  samples_per_expert: 50
  normalize_advantages: true
  expert_activation: tanh
  expert_epochs: 100
  expert_hidden_sizes: [64, 64]
  learning_rate: 0.0003
  alpha: 0.01
  beta: 64
  num_experts: 10
  cov_bound: 0.005
  mean_bound: 0.05
  projection_type: kl
  trust_region_coeff: 100

# Table "Hyperparameters for Di-SkilL, BBRL, and LinDi-SkilL for the mini golf task." (tab:minigolf_bbrl_ours),
# column Di-SkilL. The released run agrees (ALRhub/di-skill diskill/configs/mini_golf.yml).
diskill/MiniGolf-v0:
  policy: MPPolicy
  n_timesteps: 2250000  # 4500 iterations (released run) x 10 x 50
  critic_activation: tanh
  critic_hidden_sizes: [32, 32]
  critic_learning_rate: 0.0003
  critic_epochs: 100
  context_activation: tanh
  context_epochs: 100
  context_hidden_sizes: [16, 16]
  context_learning_rate: 0.0001
  context_batch_size: 5000
  samples_per_expert: 50
  normalize_advantages: true
  expert_activation: tanh
  expert_epochs: 100
  expert_hidden_sizes: [64, 64]
  learning_rate: 0.0003
  alpha: 0.0001
  beta: 1
  num_experts: 10
  cov_bound: 0.005
  mean_bound: 0.05
  projection_type: kl
  trust_region_coeff: 100

# Not from the paper: a small demo on the synthetic two-mode bandit (a few minutes on 2 CPU cores).
diskill/MultimodalBandit-v0:
  policy: MPPolicy
  n_timesteps: 20000  # 200 iterations x 4 x 25
  num_experts: 4
  samples_per_expert: 25
  context_batch_size: 500
  num_reference_contexts: 500
  expert_hidden_sizes: [32]
  critic_hidden_sizes: [32, 32]
  alpha: 0.001
  beta: 0.5

# Not from one table: rl-zoo3 uses the "default" entry for any env id not listed above (e.g. a new task). The values
# the tables share (lrs, epochs, context distribution, bounds, kappa 100, env batch 5000), with K = 10 and n = 50 of
# TT-H/BPO/MG, the networks of BPO/MG and alpha/beta of TT-H. The budget (1000 iterations) is not from the paper.
default:
  policy: MPPolicy
  n_timesteps: 500000  # 1000 iterations x 10 x 50
  critic_activation: tanh
  critic_hidden_sizes: [32, 32]
  critic_learning_rate: 0.0003
  critic_epochs: 100
  context_activation: tanh
  context_epochs: 100
  context_hidden_sizes: [16, 16]
  context_learning_rate: 0.0001
  context_batch_size: 5000
  samples_per_expert: 50
  normalize_advantages: true
  expert_activation: tanh
  expert_epochs: 100
  expert_hidden_sizes: [64, 64]
  learning_rate: 0.0003
  alpha: 0.001
  beta: 0.5
  num_experts: 10
  cov_bound: 0.005
  mean_bound: 0.05
  projection_type: kl
  trust_region_coeff: 100
