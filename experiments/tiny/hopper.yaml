# A CPU-sized Brax hopper pipeline for tests: every stage runs on real physics (curation,
# world models on 11-dim observations with the hopper's termination rule, an agent in the
# models, real-env evaluation), with budgets too small to learn a gait.
name: tiny-hopper
seed: 0

env:
  plugin: brax
  params:
    env_id: hopper
    episode_length: 200

dataset:
  plugin: curated
  params:
    transitions: 4000
    checkpoints: 2
    ppo:
      total_timesteps: 16384
      num_envs: 16

world_model:
  plugin: mlp
  ensemble:
    members: 2
  params:
    hidden_sizes: [64, 64]
    max_steps: 200        # tests: a short cap (the cap stops these members, not patience)
    eval_every: 100

sampler:
  plugin: dr

agent:
  plugin: ppo_rnn
  params:
    total_timesteps: 4096
    log_chunks: 1

evaluate:
  plugin: real_env
  curve_episodes: 0
  params:
    episodes: 4
