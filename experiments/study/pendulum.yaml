# The classic-control study, Pendulum-v1: continuous torque, a Gaussian policy head,
# actions clipped to [-2, 2]. No termination (200-step episodes). Table 7's Pendulum
# column (lr 1e-3, 32 envs, entropy 0.01, γ 0.99) did not learn on this budget; what did,
# tried once on the real env: rewards ×0.1 (per-step costs reach -16, and the value
# gradient then swamps the policy's under one global-norm clip), γ 0.95, no entropy bonus.
name: study-pendulum
seed: 0

env:
  plugin: gymnax
  params:
    env_id: Pendulum-v1

dataset:
  plugin: curated
  params:
    transitions: 200000        # Table 1: 1.92e5
    checkpoints: 10
    ppo:
      total_timesteps: 1000000
      num_envs: 32
      gamma: 0.95
      ent_coef: 0.0
      reward_scale: 0.1

world_model:
  plugin: mlp
  ensemble:
    members: 5
  params:
    hidden_sizes: [200, 200, 200]
    max_steps: 100000

sampler:
  plugin: dr

agent:
  plugin: ppo_rnn
  params:
    total_timesteps: 300000
    log_chunks: 10
    gamma: 0.95
    ent_coef: 0.0
    reward_scale: 0.1

evaluate:
  plugin: real_env
  seeds: 5
  curve_episodes: 8
  params:
    episodes: 50

sweep:
  sampler.plugin: [wm, dr, plr_pvl]
  dataset.params.ratio: [1, 5, 100]
  include:   # a second draw (dataset, ensemble, agents) at the two sparsest ratios
    - {seed: 1, dataset.params.ratio: [1, 5], sampler.plugin: [wm, dr]}
