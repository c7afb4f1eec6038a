# The classic-control study, MountainCar-v0. The curation PPO never reaches the flag on
# this budget (tried: 250k–2M steps, 16–64 envs, entropy 0.01–0.05, γ 0.999): the dataset
# holds no successful episode, so no world model can show the agent the goal. Kept in the
# study to record that, at a small agent budget.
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

world_model:
  plugin: mlp
  ensemble:
    members: 5
  params:
    hidden_sizes: [200, 200, 200]
    epochs: 8

sampler:
  plugin: dr

agent:
  plugin: ppo_rnn
  params:
    total_timesteps: 50000
    log_chunks: 5

evaluate:
  plugin: real_env
  seeds: 5
  curve_episodes: 8
  params:
    episodes: 50

sweep:
  sampler.plugin: [wm, dr]
  dataset.params.ratio: [1, 5, 100]
