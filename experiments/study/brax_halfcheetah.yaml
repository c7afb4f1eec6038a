# The Brax study, HalfCheetah (paper §5.3, Figure 7; Table 3's HalfCheetah rows; the exploitation gap):
# the samplers that pick a member per episode (wm: one model; dr) against those that pick
# one every step (dr_step) or with a probability (dr_prob), at the two sparse ratios, dr at
# 100%, and the same GRU PPO trained online on the real halfcheetah for the same 1M env steps
# (the report's reference row and line; it must reach the median behaviour checkpoint).
# Dataset and world models are experiments/halfcheetah.yaml's (a run of that manifest with the
# same --cache leaves this study its dataset and 100% ensemble), and so is the agent but for
# that manifest's 100-step episodes and behaviour term (here in their own cells); its header
# says what was measured. 3 agent seeds per cell, 20 real episodes each. Measured
# 2026-12-17/18 (docs/results.md). First run (before patience_measurements and
# data_bounds_margin): every 1%/5% cell but wm at 1% below the random policy (-351), dr at
# 100% -190.8. Rerun 2026-12-18 (dr at 100%, the online cell, the 1% cells): dr at 100%
# -381.4 [-715.3, -187.6] against the online GRU PPO's 1,487.7 [1,402.5, 1,589.9] (-0.02x
# from random): the models lose the state in the ~30 steps after a reset (open-loop error),
# where every imagined episode starts. Stages: ensembles 209 s (1%), 1,444 s (100%); agents
# 404-439 s per cell; evaluation 113-125 s; the online cell's agent 2,192 s (shared);
# dataset 2,173 s of wall time (669 s of it paused), cached since. Since 2026-12-18 (second
# sitting) imagined episodes start anywhere in the data and the headline cell has 5 seeds:
# dr at 100% 137.9 [-20.8, 1,399.1], 0.27x the online PPO (docs/results.md); the sparse cells
# stay below random. 2026-12-21 (the dataset, ensemble and online cell made again; not the
# same numbers): dr at 100% -300.9 [-712.1, 145.7] with full-length imagined episodes, 487.7
# [-470.0, 983.8] with 100-step ones (the extra include cell; 0.47x), online 1,397.3.
# 2026-12-21 (fifth sitting): the behaviour PPO takes the online PPO's optimiser settings (its
# data then reaches 1,170.4); dr at 100%: 920.7 with 100-step episodes (0.73x, 5 seeds; 639.9,
# 0.58x, at 10), 751.8 at full length (0.63x, 5 seeds), against the online PPO's 1,298.8.
# 2026-12-21 (sixth sitting): a 200k-step cap instead of 100k fits the members better (0.036-0.041)
# and transfers worse (225.2, 0.32x at 5 seeds); the cap stays.
#
#   powerkit run experiments/study/brax_hopper.yaml experiments/study/brax_halfcheetah.yaml \
#     --out runs/brax --report
name: study-brax-halfcheetah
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

evaluate:
  plugin: real_env
  seeds: 3
  curve_episodes: 4
  params:
    episodes: 20

sweep:
  sampler.plugin: [wm, dr, dr_step, dr_prob]
  dataset.params.ratio: [1, 5]
  include:
    # The headline cell (POWER against the online PPO) at 5 seeds: its 3-seed CI was too wide to tell.
    - {sampler.plugin: dr, dataset.params.ratio: 100, evaluate.seeds: 5}
    # The same with 100-step imagined episodes (truncated, bootstrapped): the best of the
    # horizons measured on 2026-12-21 (docs/results.md); Algorithm 1's full length stays the default.
    # 10 seeds: about a third of HalfCheetah's agents fail (a pose the real cheetah cannot leave,
    # which every member lets it run from), so 5 seeds' IQM swings with the draw (0.73x on seeds
    # 0-4, 0.58x on 0-9, sixth sitting).
    - {sampler.plugin: dr, dataset.params.ratio: 100, evaluate.seeds: 10, world_model.episode_steps: 100}
    # The same cell with behaviour regularisation (agent.params.bc_coef towards the best 10% of
    # episodes): experiments/halfcheetah.yaml's setting since 2026-12-25, 0.88x the online PPO on
    # seeds 0-9 (docs/results.md). Only this cell has it: the sampler cells stay Algorithm 1's agent.
    - {sampler.plugin: dr, dataset.params.ratio: 100, evaluate.seeds: 10, world_model.episode_steps: 100,
       agent.params.bc_coef: 1.0, agent.params.bc_episodes: 0.1}
    # The online baseline: the same agent and budget in the real env (no dataset, models or sampler).
    - {agent.plugin: ppo_online, sampler.plugin: dr, dataset.params.ratio: 100}
