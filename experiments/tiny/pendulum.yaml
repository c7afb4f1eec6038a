# A CPU-sized Pendulum-v1 pipeline (continuous actions, a Gaussian policy head) for tests
# and a first look. The behaviour PPO learns the swing-up; the agent run is too short to.
name: tiny-pendulum
seed: 0

env:
  plugin: gymnax
  params:
    env_id: Pendulum-v1

dataset:
  plugin: curated
  params:
    transitions: 20000
    checkpoints: 5
    ppo:
      total_timesteps: 1000000
      num_envs: 32
      gamma: 0.95
      ent_coef: 0.0
      reward_scale: 0.1

world_model:
  plugin: mlp
  ensemble:
    members: 3
  params:
    hidden_sizes: [128, 128]
    max_steps: 400        # tests: a short cap (the cap stops these members, not patience)
    eval_every: 100

sampler:
  plugin: dr

agent:
  plugin: ppo_rnn
  params:
    total_timesteps: 16384
    log_chunks: 2
    gamma: 0.95
    ent_coef: 0.0
    reward_scale: 0.1

evaluate:
  plugin: real_env
  curve_episodes: 4
  params:
    episodes: 10
