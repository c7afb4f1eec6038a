# POWER on Brax HalfCheetah (generalized physics, 1000-step episodes that never terminate):
# curate whole episodes from 10 PPO checkpoints (random init to the last), train 5 MLP world
# models to convergence, train a GRU PPO agent inside them (a random member per episode) and
# evaluate it zero-shot on real physics.
#
# CPU-sized (2 cores), measured 2026-12-17: HalfCheetah's physics is ~3x Hopper's cost here
# (~2k steps/s at 16-64 envs, docs/performance.md). The behaviour PPO (feed-forward, 32 envs
# x 128 steps, 10 epochs, lr 3e-4) went from -380 to ~550 (sampled actions; greedy 1,023)
# in 1M steps and was still improving, so it gets 1.5M here: its last checkpoints are the
# best of the run, not a plateau (§4.1's "converged" is not reached on this budget).
# Table 1's 2e6 transitions are 1e6 here. Table 7's HalfCheetah agent (5e7 steps) is in
# experiments/gpu/brax_halfcheetah.yaml.
#
# Measured 2026-12-17 (dataset stage only; it was stopped there): behaviour returns of the
# 10 checkpoints -405 -> -206 -> -246 -> -36 -> 169 -> 372 -> 525 -> 615 -> 735 -> 765
# (median 271); the online GRU PPO reached 1,713 greedy on 1M real steps. The stage took
# 3,858 s with three other runs on the cores and before curation stopped collecting
# HalfCheetah's episodes twice. This manifest at 3 seeds is the Brax study's dr-at-100% cell
# (docs/results.md). Rerun 2026-12-18 with members trained to the cap (patience_measurements)
# and imagined states kept in the data's box: real-env IQM -381.4 [-715.3, -187.6] (random
# -351.3; the first run, before those fixes, -190.8 [-610.4, 414.1]) against the online GRU
# PPO's 1,487.7: POWER fails here. The 3 x 200 models (½·MSE train 3.8e-2, 22x the paper's)
# lose the state within 5-10 open-loop steps (val_open_loop_error) where Hopper's hold 20+;
# more model on this CPU was not better at equal time. Stages: world models 1,444 s, agent
# 439 s (3 seeds), evaluate 125 s (a slower sitting: the first run took 933/277/151 s).
# The failure is in the ~30 steps after a reset, where imagined episodes start: with
# world_model.start_states=all evaluate.seeds=3 the IQM is 697.0 [-72.8, 2,075.6] (0.57x
# the online PPO from random; seeds -72.8, 2,075.6, 88.2), still short of 0.8x. This manifest
# starts there since; at 5 seeds (the study's headline cell, 2026-12-18, second sitting) the
# IQM is 137.9 [-20.8, 1,399.1]: 0.27x the online PPO (seeds 2,043.7, -75.3, 88.2, 215.4,
# 110.0; every one above random, one in five runs). Stages then, on shared cores: dataset
# 2,285 s, world models 2,926 s, agent 1,211 s (5 seeds), evaluate 508 s.
# Short imagined episodes (2026-12-21, 5 seeds each, all on one dataset and ensemble made again
# that sitting, the online PPO rerun beside them: 1,397.3): world_model.episode_steps=100 gives
# IQM 487.7 [-470.0, 983.8] (0.47x the online PPO from random), against -300.9 [-712.1, 145.7]
# for this manifest's full-length episodes (0.02x); 30, 50 and 200 steps fall between (no trend). The
# CIs overlap and 0.8x is not reached; the study runs the 100-step cell beside the default.
# The agent keeps the GRU PPO's entropy 0.01 and clip 0.5: with Table 7's HalfCheetah values
# (agent.params.ent_coef=0.003 agent.params.max_grad_norm=1.0, 100-step episodes, 5 seeds)
# the online PPO rose to 1,716.9 and POWER fell to -63.8 (0.13x; the agents exploit the
# members), and entropy 0.03 gave 384.4 (docs/results.md, 2026-12-21, second sitting).
# Two model levers, 100-step episodes, 5 seeds (2026-12-21, fourth sitting; online PPO 1,298.8):
# world_model.params.bootstrap=true 117.3 [-218.2, 462.9] (0.30x); batch_size=1024 lr=2e-3
# max_steps=80000 (3.2x the samples, val 0.035-0.044) 368.2 [-251.0, 711.9] (0.45x). Neither
# is adopted: every member still imagines the agents faster than they run.
# The behaviour PPO with the online GRU PPO's optimiser settings (lr 1e-3, 64-step rollouts,
# 4 epochs x 4 minibatches, width 128; was lr 3e-4, 128 steps, 10 x 8, width 64), same 1.5M
# steps (2026-12-21, fifth sitting): it plateaus near 950 from 0.9M steps (the old settings were
# still climbing at 766), behaviour returns -365.5 ... 1,170.4 (median 685.2). On that data,
# 5 seeds: IQM 920.7 [-135.9, 1,314.9] with 100-step imagined episodes (0.73x the online PPO's
# 1,298.8 from random; 0.78x with its random return) and 751.8 [-392.7, 1,568.9] at full length
# (0.63x / 0.68x); at 10 seeds the 100-step IQM is 639.9 [-52.1, 1,210.5] (0.58x: a third of
# the agents fail, the rest match the online PPO): the best yet, short of 0.8x. Stages: dataset 1,511 s, world models 1,178 s
# (all five at the 100k cap, still improving), agent 455 s, evaluate 133 s.
# On a 2-core AMD EPYC (2026-12-24, another draw): the 10-seed 100-step cell 1,068.9 [654.3,
# 1,367.6], 1.01x an online PPO of 1,036.9 (one of its 3 seeds stalled) and 0.78x the online
# PPO at 10 seeds (1,466.3 [1,074.4, 1,570.3], 2026-12-25); with seeds 10-19 of the same cell
# (same dataset and members, reproduced to the digit) 888.2 [584.5, 1,129.7] over 20 seeds:
# 0.68x. This manifest's full-length imagined episodes on those members: 398.8 [37.6, 566.1],
# 0.41x (10 seeds). Hold-out selection: 0.71x and 0.30x. Neither reaches 0.8x.
# Behaviour regularisation (2026-12-25, twenty-second sitting; agent.params.bc_coef: the PPO
# loss adds the policy's NLL of the dataset's actions on windows of its best 10% of episodes,
# bc_episodes): on the same dataset and members, 100-step imagined episodes, last checkpoints,
# seeds 0-9 1,250.7 [1,060.4, 1,398.3] (every seed runs, 1.2-1.9 m/s) and twenty seeds 1,172.9
# [998.3, 1,294.5]: 0.88x and 0.84x the online PPO's twenty seeds (1,470.1) from random, against
# 0.68x without the term; the coefficient (1.0 of 0.1, 1.0) and the fraction (0.1 of 1.0, 0.1)
# were chosen on seeds 10-19, which seeds 0-9 then confirmed. Imitating every episode (the
# average of all ten checkpoints) is far worse: 27.6 and -132.7 on seeds 10-19; cloning the best
# 10% with no world model (agent: bc, bc_episodes 0.1) is better: 1,462.5, 1.00x. This manifest
# runs that cell since (the measured run also had 2 hold-out members, which do not change the
# 5 members or the last checkpoints). Stages then: agent 1,217 s (10 seeds), evaluate 691 s.
# Its online baseline: powerkit run experiments/halfcheetah.yaml agent.plugin=ppo_online
# agent.params.bc_coef=0 (the online PPO has no dataset to imitate).
name: halfcheetah
seed: 0

env:
  plugin: brax
  params:
    env_id: halfcheetah

dataset:
  plugin: curated
  params:
    transitions: 1000000       # Table 1: 2e6
    checkpoints: 10
    ppo:                       # the online GRU PPO's optimiser settings (2026-12-21, fifth sitting)
      total_timesteps: 1500000
      num_envs: 32
      num_steps: 64
      update_epochs: 4
      num_minibatches: 4
      lr: 1.0e-3
      hidden_size: 128

world_model:
  plugin: mlp
  ensemble:
    members: 5
  # Brax spaces are unbounded: keep imagined states in the data's box (+10% each side),
  # or one member's error runs a rollout off to returns of -10M (measured 2026-12-18).
  data_bounds_margin: 0.1
  # Start imagined episodes at any dataset state: the models are wrong in the ~30 steps
  # after a reset (the cheetah dropping onto the ground, 3% of rows), where episode starts
  # would put every imagined episode (open-loop error by episode step, docs/results.md).
  start_states: all
  # Imagined episodes of 100 steps (truncated, bootstrapped), not Algorithm 1's full length:
  # 0.68x against 0.41x on the same members (2026-12-25, twenty seeds and ten).
  episode_steps: 100
  params:
    hidden_sizes: [200, 200, 200]
    max_steps: 100000

sampler:
  plugin: dr

agent:
  plugin: ppo_rnn
  params:
    total_timesteps: 1000000
    log_chunks: 10
    bc_coef: 1.0               # behaviour regularisation towards ...
    bc_episodes: 0.1           # ... the best 10% of the dataset's episodes (header)

evaluate:
  plugin: real_env
  curve_episodes: 4
  params:
    episodes: 20
