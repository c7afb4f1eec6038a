# POWER on pixels (paper §4.2, Table 6): Brax HalfCheetah drawn as 64x64 frames by the side
# view (stacks of 3), curated from the behaviour PPO's checkpoints (the PPO sees states; the
# dataset holds frames), an ensemble of convolutional world models, and a conv GRU agent
# trained only in imagined frames, evaluated zero-shot on real frames (3 seeds x 50 episodes,
# beside the zero-action and random policies). Writes open_loop.png (real frames beside each
# member's open-loop frames) and episode.gif (one real evaluation episode).
#
# CPU-sized (2 cores), each size chosen by measurement (docs/performance.md, docs/results.md):
# - Behaviour PPO: 1M steps, five checkpoints; 10,000 frames of whole episodes from each
#   (10 envs, one round of 1,000 steps: collect_envs).
# - World models: 3 members at narrow widths (encoder 16/32/32, dynamics 256, decoder 16;
#   Table 6: 64/128/256, 256x2, 64): 639 training frames/s at batch 32 against 353 at
#   16/32/64 and decoder 32 (benchmarks/visual_world_model.py). 3,000 steps.
# - Agent: the conv torso's gradient is the cost (547 frames/s for ARLBench's torso on stacks
#   of three); the newest frame and 16/32/32 + 256 run it 5.3x faster, which buys PPO's 4
#   epochs at 200k imagined steps (~350 steps/s through powerkit.layers.Conv).
# Measured:
# - 2-core Intel Xeon (2026-12-18), a fresh clone and venv, nothing else running: 70 minutes;
#   IQM -4.6 [-78.5, 75.5] at +0.11 m/s.
# - 2-core AMD EPYC (2026-12-24): the same manifest draws another dataset there (another CPU's
#   floats move the behaviour PPO elsewhere: returns -396 -> 363 against -405 -> 149) and runs
#   ~2.5x faster: dataset 349 s, world models 312 s, agent 926 s, evaluation ~300 s alone;
#   validation pixel MSE 4.65-4.69e-3 against 5.01e-3 (copy the last frame) and 9.80e-3 (mean
#   frame); IQM +25.4 [1.2, 49.7] at +0.03 m/s, its agent acting near zero (each member gives
#   every policy about the same whole-episode return).
# Neither beats the zero-action policy's 48.0 [47.4, 48.5]: the forward-progress criterion is
# not met. The best other setting measured is latent members with DR-Prob:
#   world_model.plugin=conv_latent world_model.params.horizon=4 world_model.params.batch_size=8
#   world_model.params.max_steps=11250 world_model.params.latent_size=256
#   world_model.known_reward=true world_model.episode_steps=20 sampler.plugin=dr_prob
#   sampler.params.p=0.1
# On the Xeon's data: six seeds IQM +40.4 [-99.7, 279.1] at +0.28 m/s (DR on the same members
# -222.5 [-374.5, -116.1]); on the EPYC's, a fresh clone in 42 minutes: -292.4 [-528.3, -106.3]
# (the members pay the agents +148 ... +753 per imagined episode for real -106 ... -528),
# where latent members with DR (sampler.plugin=dr) give +60.9 [-223.0, 346.3] at +0.25 m/s:
# three seeds do not tell the samplers apart from the draw of data and members. The best on the
# EPYC's data: those latent members with world_model.params.reward_input=next_latent and DR,
# six seeds +190.4 [-110.7, 552.7] at +0.43 m/s (2026-12-24, seventeenth sitting); with
# world_model.ensemble.holdout=2 (each seed's checkpoint chosen in two hold-out members) the
# same six agents give +427.1 [111.1, 1633.5], five above standing still, and the manifest's
# three seeds +1041.3 [-129.9, 2759.6]; on seed=1's draw that head's DR agents give -260.9 and
# this default -24.4 (eighteenth sitting); hold-out selection does not rescue that draw: -269.8,
# the hold-out members fooled as the training members are (nineteenth sitting). On behaviour data
# from experiments/halfcheetah.yaml's PPO settings (best checkpoint +1,204.8, 2026-12-25) that
# setting's members have the lowest losses measured (val pixel MSE 3.4-3.5e-3) and its agents
# stand still in a folded pose: -437.7 [-489.9, -333.6]. This default keeps the slow data.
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
    # than ARLBench's: 5x the gradient's frames/s on this CPU (header). The stack at ~equal
    # cost (81,920 steps): IQM 23.8 [-14.0, 52.3] at the zero-action policy's speed (+0.06 m/s);
    # neither separates from standing still (docs/performance.md).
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
