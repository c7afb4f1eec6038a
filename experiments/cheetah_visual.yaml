# POWER on pixels (paper §4.2, Table 6): Brax HalfCheetah drawn as 64x64 frames by the side
# view (stacks of 3), curated from the behaviour PPO's checkpoints (the PPO sees states; the
# dataset holds frames), an ensemble of convolutional world models, and a conv GRU agent
# trained only in imagined frames, evaluated zero-shot on real frames (3 seeds x 50 episodes,
# beside the zero-action and random policies). Writes open_loop.png (real frames beside each
# member's open-loop frames) and episode.gif (one real evaluation episode).
#
# CPU-sized (2 cores), chosen by measurement on this CPU, 2026-12-18. In a fresh clone and venv
# the whole run took 4,192 s (70 minutes; pip install 111 s before it), nothing else running:
# dataset 935 s, world models 1,066 s, agent 1,741 s, evaluation 413 s (docs/results.md).
# Since (3895acd) the world models train each member by its own program on a CPU: 607 s for
# the same models (docs/performance.md); evaluation adds ~110 s of imagined episodes (eval.imagined).
# - Behaviour PPO: 1M steps, five checkpoints (returns -404.8 -> -221.0 -> 68.4 -> 8.3 ->
#   148.7); 10,000 frames of whole episodes from each (10 envs, one round of 1,000 steps:
#   collect_envs).
# - World models: 3 members at narrow widths (encoder 16/32/32, dynamics 256, decoder 16;
#   Table 6: 64/128/256, 256x2, 64): 639 training frames/s at batch 32 against 353 at
#   16/32/64 and decoder 32 (benchmarks/visual_world_model.py, quiet machine). 3 epochs
#   (4,218 steps, the cap): validation pixel MSE 3.9-4.0e-3 against 4.7e-3 for copying the
#   last frame and 7.6e-3 for the mean frame.
# - Agent: the conv torso's gradient is the cost (547 frames/s for ARLBench's torso on stacks
#   of three); newest frame and 16/32/32 + 256 run it 5.3x faster, which buys PPO's 4 epochs.
#   The stage runs ~350 imagined steps/s (46 before powerkit.layers.Conv: XLA:CPU slowed the
#   convolutions' gradients inside PPO's scans, benchmarks/conv_in_loops.py). Result: the
#   agent moves forward (+0.11 m/s against the zero-action policy's +0.05) but its IQM return,
#   -4.6 [-78.5, 75.5], does not beat the zero-action policy's 48.0: it pays the control cost.
# Not better (2026-12-18, docs/results.md): faster behaviour data and a 2.5 m view
# (dataset.params.ppo.total_timesteps=2000000 env.params.pixels.view_width=2.5: IQM -19.8
# [-94.8, 28.9], every imagined episode pays ~2.7/step whatever the policy), and on those
# models 10-step imagined episodes (world_model.episode_steps=10: -126.7 [-226.6, -58.6]; on
# this manifest's own data and models 1.9 [-51.5, 42.1]).
# Table 6's sizes, and the paper's agent budget, are experiments/gpu/cheetah_visual.yaml.
# The figures above are of frames whose ground slid by whole pixels; since d524068 it slides
# sub-pixel with more contrast (docs/results.md, tenth and eleventh sittings). On those frames
# these conv members reach validation pixel MSE 4.4-4.6e-3 against 5.2e-3 (copy the last
# frame) and 10.5e-3 (mean frame), reward MSE 0.044-0.049; their agent with 20-step imagined
# episodes does not move (-159.1 [-219.2, -117.0]). The latent members (conv_latent, horizon 4,
# batch 8, max_steps 5000, latent 256, known_reward, episode_steps 20) miss the copy one step
# ahead in two of three members, and train two seeds that run (+943.8, +441.2) and one that
# runs backwards (-3,364.9): IQM -659.9. Neither meets the forward-progress criterion.
# Trained two epochs (max_steps 11250, 2,067 s) the latent members reach 3.9e-3 (all three
# under the copy), and their agent does not run: IQM -198.7 at 200k steps, -212.6 at 400k.
# Those latent agents trained in an env that started each episode from the latent of the member
# it left (fixed e3cd99c). Fixed, on the two-epoch latent members: DR -173.7 [-286.4, -71.9];
# sampler.plugin=dr_prob sampler.params.p=0.1 +180.3 [-45.7, 473.5] (seeds +113.0, +473.5,
# -45.7; +0.35 m/s); six seeds each (evaluate.first_seed=3): DR -222.5 [-374.5, -116.1],
# DR-Prob p=0.1 +40.4 [-99.7, 279.1] at +0.28 m/s: the best yet, still below standing still,
# not this manifest's default; p=0.2 -144.0 (three seeds; docs/results.md).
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
  # Latent members (worldmodels/latent.py): the member steps a latent state and decodes it,
  # trained on windows of 4 chained rows, so its own prediction is what it learns to go on from.
  plugin: conv_latent
  ensemble:
    members: 3
  # As for the state models (experiments/halfcheetah.yaml): imagined episodes start at any
  # dataset frame, not only in the ~30 steps after a reset where the models are worst.
  start_states: all
  # The reward is the env's own function of the action and the predicted state (the control
  # cost is exact: members that underprice saturated actions were what the agent exploited).
  known_reward: true
  episode_steps: 20
  params:
    encoder_channels: [16, 32, 32]
    dynamics_hidden: [256]
    decoder_channels: 16
    reward_hidden: 128
    latent_size: 256
    horizon: 4
    batch_size: 8
    lr: 5.0e-4
    max_steps: 11250
    eval_every: 1000

sampler:
  # DR-Prob (resample the member with probability p each step) separates from DR on these
  # members over six seeds (docs/results.md, fifteenth sitting).
  plugin: dr_prob
  params:
    p: 0.1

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
