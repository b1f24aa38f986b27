# BBRL (sb3_diskill.BBRL, policy "MPPolicy": one neural Gaussian expert with trust regions) in rl-zoo3's format.
#   python -m sb3_diskill.train --algo bbrl --env <id>
# Values are the BBRL columns of the paper's hyperparameter tables (each entry names its table).
#
# Table row -> argument:
#   number samples per component -> samples_per_iteration (contexts come from the env: no context distribution)
#   hidden sizes expert / critic -> expert_hidden_sizes / critic_hidden_sizes
#   expert / critic activation -> expert_activation / critic_activation
#   lr policy / lr critic -> learning_rate / critic_learning_rate;  epochs / critic epochs -> expert_epochs / critic_epochs
#   mean bound / covariance bound / projection type / trust region coefficient
#     -> mean_bound / cov_bound / projection_type / trust_region_coeff;  normalize advantages -> normalize_advantages
#   Fixed in the code: "batch size per component" = samples_per_iteration (full batch), covariance full,
#   initialization orthogonal, optimizers adam, discount factor 1.
#
# n_timesteps counts EPISODES. The tables give no budget: each task gets the episode budget of Di-SkilL's entry
# (diskill.yml), which the paper's curves share on their x axis; learn() runs whole iterations, so the last one may
# overshoot by less than samples_per_iteration. No VecNormalize, one env.

# Table "Hyperparameters for Di-SkilL and BBRL on TT." (tab:hyperparams_ablation_bbrl_ours), column BBRL.
diskill/TableTennis-v0:
  policy: MPPolicy
  n_timesteps: 1125000  # about 5383 iterations x 209: the episode budget of Di-SkilL's entry (4500 x 5 x 50, assumed)
  critic_activation: tanh
  critic_hidden_sizes: [32, 32]
  critic_learning_rate: 0.0003
  critic_epochs: 100
  samples_per_iteration: 209
  normalize_advantages: true
  expert_activation: tanh
  expert_epochs: 100
  expert_hidden_sizes: [32]
  learning_rate: 0.0003
  cov_bound: 0.001
  mean_bound: 0.05
  projection_type: kl
  trust_region_coeff: 25

# Table "Hyperparameters for Di-SkilL, BBRL, LinDi-SkilL, and PPO on 5LR." (tab:Reacher_bbrl_ours), column BBRL.
diskill/Reacher5L-v0:
  policy: MPPolicy
  n_timesteps: 1125000  # about 4688 iterations x 240: the episode budget of Di-SkilL's entry (4500 x 10 x 25, assumed)
  critic_activation: tanh
  critic_hidden_sizes: [32, 32]
  critic_learning_rate: 0.0003
  critic_epochs: 100
  samples_per_iteration: 240
  normalize_advantages: true
  expert_activation: tanh
  expert_epochs: 100
  expert_hidden_sizes: [64, 64]
  learning_rate: 0.0003
  cov_bound: 0.005
  mean_bound: 0.05
  projection_type: kl
  trust_region_coeff: 25

# Not from the paper: diskill/Reacher5LGoalSwitch-v0 is this project's task (issue 38, docs/REPLANNING.md),
# not the paper's. The 5LR entry's settings (tab:Reacher_bbrl_ours, column BBRL). Open loop, as here, its
# success is capped near 56%; the replanning variant (python -m sb3_diskill.evaluate --algos bbrl_replan,
# sb3_diskill.zoo.REPLANNING) runs this entry with env_kwargs replan: {plans: 4} added.
diskill/Reacher5LGoalSwitch-v0:
  policy: MPPolicy
  n_timesteps: 1125000  # the 5LR entry's budget
  critic_activation: tanh
  critic_hidden_sizes: [32, 32]
  critic_learning_rate: 0.0003
  critic_epochs: 100
  samples_per_iteration: 240
  normalize_advantages: true
  expert_activation: tanh
  expert_epochs: 100
  expert_hidden_sizes: [64, 64]
  learning_rate: 0.0003
  cov_bound: 0.005
  mean_bound: 0.05
  projection_type: kl
  trust_region_coeff: 25

# Not from the paper: diskill/BoxPushingObstacleGoalSwitch-v0 is this project's task (issue 38,
# docs/REPLANNING.md), not the paper's. The BPO entry's settings (tab:BoxP_bbrl_ours, column BBRL). Open
# loop, as here, its success is capped at 50%; the replanning variant (python -m sb3_diskill.evaluate --algos
# bbrl_replan, sb3_diskill.zoo.REPLANNING) runs this entry with env_kwargs replan: {plans: 4}
# added, i.e. every 25 of BPO's 100 steps: the turned goal is seen at the switch (0.5 s).
diskill/BoxPushingObstacleGoalSwitch-v0:
  policy: MPPolicy
  n_timesteps: 2250000  # the BPO entry's budget
  critic_activation: tanh
  critic_hidden_sizes: [32, 32]
  critic_learning_rate: 0.0003
  critic_epochs: 100
  samples_per_iteration: 500
  normalize_advantages: true
  expert_activation: tanh
  expert_epochs: 100
  expert_hidden_sizes: [64, 64]
  learning_rate: 0.0003
  cov_bound: 0.0005
  mean_bound: 0.05
  projection_type: kl
  trust_region_coeff: 25

# Table "Hyperparameters for Di-SkilL, BBRL, and LinDi-SkilL for the Hard Table Tennis Task (TT-H)."
# (tab:hyperparams_extended_TT_bbrl_ours), column BBRL.
diskill/TableTennisHard-v0:
  policy: MPPolicy
  n_timesteps: 2250000  # about 10766 iterations x 209: the episode budget of Di-SkilL's entry (4500 x 10 x 50)
  critic_activation: tanh
  critic_hidden_sizes: [32, 32]
  critic_learning_rate: 0.0003
  critic_epochs: 100
  samples_per_iteration: 209
  normalize_advantages: true
  expert_activation: tanh
  expert_epochs: 100
  expert_hidden_sizes: [32, 32]
  learning_rate: 0.0003
  cov_bound: 0.0005
  mean_bound: 0.05
  projection_type: kl
  trust_region_coeff: 25

# Table "Hyperparameters for Di-SkilL, BBRL, and LinDi-SkilL for the Hopper Jump Task (HJ)."
# (tab:hyperparams_hopper_jump), column BBRL.
diskill/HopperJump-v0:
  policy: MPPolicy
  n_timesteps: 336000  # 1680 iterations x 200: the episode budget of Di-SkilL's entry (1400 x 3 x 80)
  critic_activation: tanh
  critic_hidden_sizes: [64, 64]
  critic_learning_rate: 0.0001
  critic_epochs: 100
  samples_per_iteration: 200
  normalize_advantages: true
  expert_activation: tanh
  expert_epochs: 100
  expert_hidden_sizes: [32, 32]
  learning_rate: 0.0003
  cov_bound: 0.05
  mean_bound: 0.1
  projection_type: kl
  trust_region_coeff: 25

# Table "Hyperparameters for Di-SkilL, BBRL, LinDi-SkilL, and PPO for Box Pushing Obstacle task (BPO)."
# (tab:BoxP_bbrl_ours), column BBRL.
diskill/BoxPushingObstacle-v0:
  policy: MPPolicy
  n_timesteps: 2250000  # 4500 iterations x 500: the episode budget of Di-SkilL's entry (4500 x 10 x 50)
  critic_activation: tanh
  critic_hidden_sizes: [32, 32]
  critic_learning_rate: 0.0003
  critic_epochs: 100
  samples_per_iteration: 500
  normalize_advantages: true
  expert_activation: tanh
  expert_epochs: 100
  expert_hidden_sizes: [64, 64]
  learning_rate: 0.0003
  cov_bound: 0.0005
  mean_bound: 0.05
  projection_type: kl
  trust_region_coeff: 25

# Table "Hyperparameters for Di-SkilL, BBRL, and LinDi-SkilL for the mini golf task." (tab:minigolf_bbrl_ours),
# column BBRL.
diskill/MiniGolf-v0:
  policy: MPPolicy
  n_timesteps: 2250000  # 4500 iterations x 500: the episode budget of Di-SkilL's entry (4500 x 10 x 50)
  critic_activation: tanh
  critic_hidden_sizes: [32, 32]
  critic_learning_rate: 0.0003
  critic_epochs: 100
  samples_per_iteration: 500
  normalize_advantages: true
  expert_activation: tanh
  expert_epochs: 100
  expert_hidden_sizes: [128, 128]
  learning_rate: 0.0003
  cov_bound: 0.001
  mean_bound: 0.05
  projection_type: kl
  trust_region_coeff: 25

# Not from the paper: a small demo on the synthetic two-mode bandit (one Gaussian must commit to one mode).
diskill/MultimodalBandit-v0:
  policy: MPPolicy
  n_timesteps: 20000  # 200 iterations x 100
  samples_per_iteration: 100
  expert_hidden_sizes: [32]
  critic_hidden_sizes: [32, 32]

# Not from one table: rl-zoo3 uses "default" for env ids not listed above. The values the BBRL columns share (lrs,
# epochs, critic [32, 32], mean bound 0.05, kappa 25), expert [64, 64] and 240 samples of 5LR/BPO, cov bound 0.001
# (TT, MG). The budget (1000 iterations) is not from the paper.
default:
  policy: MPPolicy
  n_timesteps: 240000  # 1000 iterations x 240
  critic_activation: tanh
  critic_hidden_sizes: [32, 32]
  critic_learning_rate: 0.0003
  critic_epochs: 100
  samples_per_iteration: 240
  normalize_advantages: true
  expert_activation: tanh
  expert_epochs: 100
  expert_hidden_sizes: [64, 64]
  learning_rate: 0.0003
  cov_bound: 0.001
  mean_bound: 0.05
  projection_type: kl
  trust_region_coeff: 25
