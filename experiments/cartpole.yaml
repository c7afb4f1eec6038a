# POWER on CartPole-v1: curate a dataset with PPO checkpoints, train an ensemble of 10 MLP
# world models, train a GRU PPO agent inside them (a random member per episode), and
# evaluate it zero-shot in the real env.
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
    members: 10
  params:
    hidden_sizes: [256, 256, 256]
    epochs: 8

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
