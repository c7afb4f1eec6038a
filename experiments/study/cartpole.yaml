# The classic-control study, CartPole-v1 (paper §5.1–5.2, Figures 4–5): a single world
# model (wm) against the ensemble (dr) as the data shrinks. 5 seeds per cell, vmapped.
# Run the whole study with:  powerkit run experiments/study/*.yaml --out runs/study --report
name: study-cartpole
seed: 0

env:
  plugin: gymnax
  params:
    env_id: CartPole-v1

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
    total_timesteps: 250000
    log_chunks: 10

evaluate:
  plugin: real_env
  seeds: 5
  curve_episodes: 8
  params:
    episodes: 50

sweep:
  sampler.plugin: [wm, dr]
  dataset.params.ratio: [1, 5, 20, 100]
  include:   # a second draw (dataset, ensemble, agents) at the two sparsest ratios
    - {seed: 1, dataset.params.ratio: [1, 5]}
