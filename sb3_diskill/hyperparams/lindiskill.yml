# LinDi-SkilL = Di-SkilL with linear experts (sb3_diskill.DiSkilL, policy "LinearMPPolicy") in rl-zoo3's format.
#   python -m sb3_diskill.train --algo lindiskill --env <id>
# Values are the LinDi-SkilL columns of the paper's hyperparameter tables (each entry names its table); the tables
# list LinDi-SkilL for 5LR, TT-H, HJ, BPO and MG (not for TT). The row -> argument mapping is the one in diskill.yml.
# Linear experts have no hidden layers and no activation ("--" in the tables): expert_hidden_sizes is forced to [].
# n_timesteps counts EPISODES (iterations x num_experts x samples_per_expert), the same budget as Di-SkilL's entry
# of the task (see diskill.yml). No VecNormalize, one env.

# Table "Hyperparameters for Di-SkilL, BBRL, LinDi-SkilL, and PPO on 5LR." (tab:Reacher_bbrl_ours), column LinDi-SkilL.
diskill/Reacher5L-v0:
  policy: LinearMPPolicy
  n_timesteps: 1125000  # 4500 iterations (assumed, as Di-SkilL) x 10 x 25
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
  expert_epochs: 100
  learning_rate: 0.0003
  alpha: 0.01
  beta: 8
  num_experts: 10
  cov_bound: 0.0005
  mean_bound: 0.05
  projection_type: kl
  trust_region_coeff: 100

# Table "Hyperparameters for Di-SkilL, BBRL, and LinDi-SkilL for the Hard Table Tennis Task (TT-H)."
# (tab:hyperparams_extended_TT_bbrl_ours), column LinDi-SkilL.
diskill/TableTennisHard-v0:
  policy: LinearMPPolicy
  n_timesteps: 2250000  # 4500 iterations (as Di-SkilL's released run) x 10 x 50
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
  expert_epochs: 100  # the table's "epochs" row is empty for LinDi-SkilL: 100 as in every other column and table
  learning_rate: 0.0003
  alpha: 0.001
  beta: 0.5
  num_experts: 10
  cov_bound: 0.001
  mean_bound: 0.05
  projection_type: kl
  trust_region_coeff: 100

# Table "Hyperparameters for Di-SkilL, BBRL, and LinDi-SkilL for the Hopper Jump Task (HJ)."
# (tab:hyperparams_hopper_jump), column LinDi-SkilL.
diskill/HopperJump-v0:
  policy: LinearMPPolicy
  n_timesteps: 336000  # 1400 iterations (as Di-SkilL's released run) x 3 x 80
  critic_activation: tanh
  critic_hidden_sizes: [64, 64]
  critic_learning_rate: 0.0001
  critic_epochs: 100
  context_activation: tanh
  context_epochs: 100
  context_hidden_sizes: [16, 16]
  context_learning_rate: 0.0001
  context_batch_size: 1000
  samples_per_expert: 80
  normalize_advantages: true
  expert_epochs: 100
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
# (tab:BoxP_bbrl_ours), column LinDi-SkilL.
diskill/BoxPushingObstacle-v0:
  policy: LinearMPPolicy
  n_timesteps: 2250000  # 4500 iterations (as Di-SkilL's released run) x 10 x 50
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
  expert_epochs: 100
  learning_rate: 0.0003
  alpha: 0.0001
  beta: 64
  num_experts: 10
  cov_bound: 0.001
  mean_bound: 0.05
  projection_type: kl
  trust_region_coeff: 100

# Table "Hyperparameters for Di-SkilL, BBRL, and LinDi-SkilL for the mini golf task." (tab:minigolf_bbrl_ours),
# column LinDi-SkilL.
diskill/MiniGolf-v0:
  policy: LinearMPPolicy
  n_timesteps: 2250000  # 4500 iterations (as Di-SkilL's released run) x 10 x 50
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
  expert_epochs: 100
  learning_rate: 0.0003
  alpha: 0.0001
  beta: 1
  num_experts: 10
  cov_bound: 0.001
  mean_bound: 0.01
  projection_type: kl
  trust_region_coeff: 100

# Not from the paper: a small demo on the synthetic two-mode bandit (its modes move linearly with the context).
diskill/MultimodalBandit-v0:
  policy: LinearMPPolicy
  n_timesteps: 20000  # 200 iterations x 4 x 25
  num_experts: 4
  samples_per_expert: 25
  context_batch_size: 500
  num_reference_contexts: 500
  critic_hidden_sizes: [32, 32]
  alpha: 0.001
  beta: 0.5

# Not from one table: rl-zoo3 uses "default" for env ids not listed above. The values the LinDi-SkilL columns share
# (lrs, epochs, context distribution, mean bound 0.05, kappa 100, env batch 5000), K = 10 and n = 50 of TT-H/BPO/MG,
# cov bound 0.001 (TT-H, BPO, MG) and alpha/beta of TT-H. The budget (1000 iterations) is not from the paper.
default:
  policy: LinearMPPolicy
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
  expert_epochs: 100
  learning_rate: 0.0003
  alpha: 0.001
  beta: 0.5
  num_experts: 10
  cov_bound: 0.001
  mean_bound: 0.05
  projection_type: kl
  trust_region_coeff: 100
