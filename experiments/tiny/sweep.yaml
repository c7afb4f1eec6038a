# A CPU-sized sweep for tests and a first look at sweeps and reports: two samplers ×
# two data ratios on tiny CartPole, two seeds each. The dataset is made once and each
# ratio's ensemble once (the stage cache); only the agents are trained per cell.
name: tiny-sweep
seed: 0

env:
  plugin: gymnax
  params:
    env_id: CartPole-v1

dataset:
  plugin: curated
  params:
    transitions: 10000
    checkpoints: 4
    ppo:
      total_timesteps: 60000

world_model:
  plugin: mlp
  ensemble:
    members: 3
  params:
    hidden_sizes: [64, 64]
    max_steps: 150
    eval_every: 50

sampler:
  plugin: dr

agent:
  plugin: ppo_rnn
  params:
    num_envs: 16
    num_steps: 32
    total_timesteps: 24576
    log_chunks: 3
    hidden_size: 32

evaluate:
  plugin: real_env
  seeds: 2
  curve_episodes: 4
  params:
    episodes: 8

sweep:
  sampler.plugin: [wm, dr]
  dataset.params.ratio: [20, 100]
