# The state twin of experiments/cheetah_visual.yaml, for the comparison the visual issue
# asks for: the same Brax HalfCheetah physics, the same behaviour PPO, checkpoints and
# episodes (same seed and dataset params: the pixel dataset's frames are drawn from these
# very episodes' positions), the same agent budget and PPO settings, evaluated the same way
# (3 seeds x 50 episodes) -- with state vectors, 3 MLP world models (experiments/
# halfcheetah.yaml's) and the dense GRU actor-critic in place of frames, conv models and the
# conv GRU. Measured 2026-12-18 (3 seeds x 50 episodes; zero-action policy 48.0 [47.4, 48.5],
# random -369.4): at 200k agent steps per seed IQM 170.8 [-21.2, 499.7], forward velocity
# +0.25 m/s; at 250k -286.2 [-500.3, 82.2], -0.13 m/s (seed to seed more than the budget).
# Stages: dataset 851 s, world models 140 s (patience stopped all three), agent 191 s,
# evaluate 842 s (shared cores). Figures: docs/results.md, "The visual world model".
name: cheetah-visual-state
seed: 0

env:
  plugin: brax
  params:
    env_id: halfcheetah

dataset:
  plugin: curated
  params:
    transitions: 50000
    checkpoints: 5
    collect_envs: 10
    ppo:
      total_timesteps: 1000000
      num_envs: 32
      num_steps: 128
      update_epochs: 10
      num_minibatches: 8
      lr: 3.0e-4

world_model:
  plugin: mlp
  ensemble:
    members: 3
  # As experiments/halfcheetah.yaml: imagined states kept in the data's box (+10%), and
  # imagined episodes started at any dataset state.
  data_bounds_margin: 0.1
  start_states: all
  params:
    hidden_sizes: [200, 200, 200]
    max_steps: 100000

sampler:
  plugin: dr

agent:
  plugin: ppo_rnn
  params:
    network: gru
    hidden_size: 128
    num_envs: 32
    num_steps: 64
    update_epochs: 4
    num_minibatches: 4
    lr: 1.0e-3
    ent_coef: 0.003
    max_grad_norm: 1.0
    total_timesteps: 200000
    log_chunks: 5

evaluate:
  plugin: real_env
  seeds: 3
  curve_episodes: 0
  params:
    episodes: 50
