# POWER on pixels (paper §4.2, Table 6): Brax HalfCheetah drawn as 64x64 frames by the side
# view (stacks of 3), curated from the behaviour PPO's checkpoints (the PPO sees states; the
# dataset holds frames), an ensemble of convolutional world models, and a conv GRU agent
# trained only in imagined frames, evaluated zero-shot on real frames (3 seeds x 50 episodes,
# beside the zero-action and random policies). Writes open_loop.png (real frames beside each
# member's open-loop frames) and episode.gif (one real evaluation episode).
#
# CPU-sized (2 cores): every size below was chosen by measurement on this CPU, 2026-12-18.
# - Behaviour PPO: 1M steps (~1.6k steps/s here: ~11 min), five checkpoints; 10,000 frames of
#   whole episodes from each (10 envs, one round of 1,000 steps: collect_envs).
# - World models: 3 members at narrow widths (encoder 16/32/32, dynamics 256, decoder 16;
#   Table 6: 64/128/256, 256x2, 64): one training step of all three at batch 32 runs 639
#   frames/s here against 353 at 16/32/64 and decoder 32 (benchmarks/visual_world_model.py,
#   quiet machine), so 8,000 steps are ~20 minutes, ~6 epochs of the training split.
# - Agent: ARLBench's conv torso is the cost here: its gradient runs 547 frames/s on stacks
#   of three (1,081 on single frames), so each rollout is used for one epoch (4 minibatches),
#   and each seed trains 250k imagined steps (~12 min per seed).
# Table 6's sizes, and the paper's agent budget, are experiments/gpu/cheetah_visual.yaml.
name: cheetah-visual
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
  plugin: conv
  ensemble:
    members: 3
  # As for the state models (experiments/halfcheetah.yaml): imagined episodes start at any
  # dataset frame, not only in the ~30 steps after a reset where the models are worst.
  start_states: all
  params:
    encoder_channels: [16, 32, 32]
    dynamics_hidden: [256]
    decoder_channels: 16
    reward_hidden: 128
    batch_size: 32
    lr: 5.0e-4
    max_steps: 3000
    eval_every: 1000

sampler:
  plugin: dr

agent:
  plugin: ppo_rnn
  params:
    network: conv_gru
    # The torso sees the newest frame (the GRU carries the motion) through narrower layers
    # than ARLBench's: 5x the gradient's frames/s on this CPU (header).
    frames_seen: newest
    torso_channels: [16, 32, 32]
    torso_dense: 256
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
  # The real-env learning curve (and the exploitation gap) plays real frames in the host
  # loop after each chunk: off here, where every imagined step counts; set curve_episodes to have it.
  curve_episodes: 0
  params:
    episodes: 50
