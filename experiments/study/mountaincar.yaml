# The classic-control study, MountainCar-v0. Only reaching the flag ends an episode
# early, and the car's velocity spans ±0.07 next to a position span of 1.8: with raw
# observations the curation PPO never reached the flag (tried 250k–5M steps, 16–64 envs,
# entropy 0–0.05, γ 0.999). `normalize_obs` scales both to [-1, 1] by the observation
# space's bounds; then the behaviour PPO reaches the flag by ~600k–900k real steps (the
# checkpoints span -200 to ~-110), and the POWER agent learns in the models by ~400k steps
# (rewards ×0.1 as for Acrobot, lr 2e-3: on the real env it learned by ~450k steps against
# ~700k at lr 1e-3).
name: study-mountaincar
seed: 0

env:
  plugin: gymnax
  params:
    env_id: MountainCar-v0

dataset:
  plugin: curated
  params:
    transitions: 100000        # Table 1: 1.03e5
    checkpoints: 10
    ppo:
      total_timesteps: 1500000
      normalize_obs: true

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
    total_timesteps: 600000
    log_chunks: 10
    lr: 0.002
    reward_scale: 0.1
    normalize_obs: true

evaluate:
  plugin: real_env
  seeds: 5
  curve_episodes: 8
  params:
    episodes: 50

sweep:
  sampler.plugin: [wm, dr]
  dataset.params.ratio: [1, 5, 100]
  include:   # a second draw (dataset, ensemble, agents) at the two sparsest ratios
    - {seed: 1, dataset.params.ratio: [1, 5]}
