# The latent visual pipeline at test size (tests/test_latent_world_model.py; the conv one: tests/test_pixel_env.py): the tiny visual
# manifest with world_model: conv_latent (members that step a latent state, trained on
# windows of 4 chained rows). Nothing here learns to run; it checks that every stage fits.
name: tiny-cheetah-visual-latent
seed: 0

env:
  plugin: brax
  params:
    env_id: halfcheetah
    backend: spring
    episode_length: 40
    pixels:
      size: 64
      frame_stack: 2

dataset:
  plugin: curated
  params:
    transitions: 400
    checkpoints: 1

world_model:
  plugin: conv_latent
  ensemble:
    members: 2
  params:
    encoder_channels: [8, 16, 16]
    dynamics_hidden: [64]
    decoder_channels: 8
    reward_hidden: 32
    latent_size: 32
    horizon: 4
    batch_size: 16
    lr: 1.0e-3
    max_steps: 40
    eval_every: 20

sampler:
  plugin: dr

agent:
  plugin: ppo_rnn
  params:
    network: conv_gru
    hidden_size: 32
    num_envs: 4
    num_steps: 16
    total_timesteps: 128
    log_chunks: 1

evaluate:
  plugin: real_env
  # 8 = the evaluation's batch (2 episodes x greedy, sampled, random, zero-action): the host
  # loop's jitted physics step then compiles once for both (~12 s each on 2 cores).
  curve_episodes: 8
  params:
    episodes: 2
