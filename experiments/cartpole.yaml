# POWER on CartPole-v1: curate a dataset of whole episodes from PPO checkpoints, train an
# ensemble of 5 MLP world models until their validation loss stops improving, train a GRU
# PPO agent inside them (a random member per episode), and evaluate it zero-shot in the
# real env. (5 members of 3x200, as in the study: 10 of 3x256 trained to convergence cost
# more than the quick start's 5-minute budget on a 2-core CPU.)
name: cartpole
seed: 0

env:
  plugin: gymnax
  params:
    env_id: CartPole-v1

dataset:
  plugin: curated
  params:
    transitions: 100000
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
    total_timesteps: 1000000

evaluate:
  plugin: real_env
  params:
    episodes: 50
