# A CPU-sized CartPole pipeline for tests and a first look: small data, a small
# ensemble, a short agent run. Finishes in about a minute.
name: tiny-cartpole
seed: 0

env:
  plugin: gymnax
  params:
    env_id: CartPole-v1

dataset:
  plugin: curated
  params:
    transitions: 20000
    checkpoints: 5
    ppo:
      total_timesteps: 100000

world_model:
  plugin: mlp
  ensemble:
    members: 4
  params:
    hidden_sizes: [128, 128]
    max_steps: 400        # tests: a short cap (the cap stops these members, not patience)
    eval_every: 100

sampler:
  plugin: dr

agent:
  plugin: ppo_rnn
  params:
    total_timesteps: 200000
    log_chunks: 4

evaluate:
  plugin: real_env
  params:
    episodes: 20
