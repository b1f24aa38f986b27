batch_size: 512
clip_range_vf: 0.2
gamma: 1.0
learning_rate: 0.0003
max_grad_norm: 0.5
n_envs: 16
n_epochs: 10
n_steps: 1024
normalize: true
normalize_advantage: true
policy: MlpPolicy
policy_kwargs: dict(net_arch=dict(pi=[32, 32], vf=[32, 32]), activation_fn=nn.Tanh,
  ortho_init=True)
