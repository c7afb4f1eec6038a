# The classic-control study, Acrobot-v1. Table 7's Acrobot column: lr 5e-4, 16 envs,
# entropy 0.01, γ 0.99 — here with 32 envs per agent and lr 1e-3 (as our CartPole agent),
# because the GRU's backprop-through-time dominates on a CPU and wants wider batches —
# and rewards ×0.1: with -1 per step over 500-step episodes the value targets reach -100,
# and the value gradient through the shared GRU swamped the policy's (measured on the real
# env, 300k steps: -495 unscaled, -81 with reward_scale 0.1, learned by 60k steps).
name: study-acrobot
seed: 0

env:
  plugin: gymnax
  params:
    env_id: Acrobot-v1

dataset:
  plugin: curated
  params:
    transitions: 100000        # Table 1: 1.02e5
    checkpoints: 10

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
    total_timesteps: 150000
    log_chunks: 10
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
