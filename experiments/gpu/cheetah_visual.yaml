# experiments/cheetah_visual.yaml at the paper's scale, for a GPU: Table 6's visual world
# model (encoder 64/128/256, 3x3 stride 2, SAME; dynamics 256; reward head 256; lr 1e-4,
# batch 8) in an ensemble of 5, vmapped on the device (member_axis auto: one program), on
# 200,000 curated 64px frames from 10 behaviour checkpoints of Table 7's HalfCheetah PPO,
# and the conv GRU agent (ARLBench's torso) at 1e7 imagined steps with Table 7's
# HalfCheetah settings. Members train until patience stops them (Table 6's 100 epochs of
# 1.8e5 rows at batch 8 are 2.25e6 steps: the cap is 5e5). The frames, 2.4 GB as uint8,
# stay on the device below world_model.params.feed's 1 GiB threshold only with feed: device;
# auto keeps them in host memory and sends each minibatch. Not run here (no GPU in this
# project's sessions so far): docs/performance.md says what was measured where.
name: gpu-cheetah-visual
seed: 0

env:
  plugin: brax
  params:
    env_id: halfcheetah
    pixels:
      size: 64
      frame_stack: 3

dataset:
  plugin: curated
  params:
    transitions: 200000
    checkpoints: 10
    collect_envs: 20
    ppo:
      total_timesteps: 20000000
      num_envs: 512
      num_steps: 64
      update_epochs: 4
      num_minibatches: 8
      lr: 1.0e-3
      ent_coef: 0.003
      max_grad_norm: 1.0

world_model:
  plugin: conv
  ensemble:
    members: 5
  start_states: all
  params:
    encoder_channels: [64, 128, 256]
    dynamics_hidden: [256, 256]
    decoder_channels: 64
    reward_hidden: 256
    batch_size: 8
    lr: 1.0e-4
    max_steps: 500000
    eval_every: 5000

sampler:
  plugin: dr

agent:
  plugin: ppo_rnn
  params:
    network: conv_gru
    hidden_size: 256
    num_envs: 64
    num_steps: 64
    num_minibatches: 64
    lr: 1.0e-3
    ent_coef: 0.003
    max_grad_norm: 1.0
    total_timesteps: 10000000
    log_chunks: 20

evaluate:
  plugin: real_env
  seeds: 5
  curve_episodes: 0
  params:
    episodes: 50
