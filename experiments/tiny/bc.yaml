# Behaviour cloning on the tiny CartPole dataset: an offline baseline that needs no world
# model or sampler (agent bc requires only a dataset). The dataset is tiny/cartpole.yaml's,
# so after that manifest ran it comes from the stage cache.
name: tiny-bc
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

agent:
  plugin: bc
  params:
    epochs: 20

evaluate:
  plugin: real_env
  curve_episodes: 0
  params:
    episodes: 20
