# POWER on Brax Hopper (generalized physics, 1000-step episodes): curate whole episodes from
# 9 PPO checkpoints (random init to converged), train 5 MLP world models to convergence,
# train a GRU PPO agent inside them (a random member per episode, the hopper's own
# healthy-state rule ending imagined episodes) and evaluate it zero-shot on real physics.
#
# CPU-sized (2 cores), measured 2026-12-17: the behaviour PPO (feed-forward, 32 envs x 128
# steps, 10 epochs, lr 3e-4 as Table 7's Hopper column) climbs to ~530 by 500k steps and
# stays there to 1M (episodes ~160 steps: it dives forward), so 800k steps gives the last
# checkpoints converged (§4.1: stop after one or two); Table 1's 2e6 transitions are 1e6
# here (collection and world-model epochs are halved; at 1% the models still see 10k).
# The same GRU PPO online on the real hopper reaches ~600 (sampled actions) in 1M steps, the
# budget the agent gets here. Table 7's Hopper agent (512 envs, 5e7 steps) is in
# experiments/gpu/brax_hopper.yaml.
#
# Measured 2026-12-17: this manifest at 3 seeds is the Brax study's `dr` at 100% cell
# (experiments/study/brax_hopper.yaml; docs/results.md): real-env IQM 626.2 [424.0, 811.8]
# greedy over 20 episodes x 3 seeds (random 15.8), the same GRU PPO online on 1M real steps
# 620.7 [463.1, 933.7] (POWER 1.01x of it from random); behaviour checkpoints 16 -> 447
# (median 382). Stage seconds alone on the cores: dataset 800, world models 1,012 (patience
# stopped all 5), agent 493 for 3 seeds (with the GRU before its rewrite on 2026-12-17,
# docs/performance.md), evaluate 146 -- about 35 minutes with this manifest's one seed.
name: hopper
seed: 0

env:
  plugin: brax
  params:
    env_id: hopper

dataset:
  plugin: curated
  params:
    transitions: 1000000       # Table 1: 2e6
    checkpoints: 9
    ppo:
      total_timesteps: 800000
      num_envs: 32
      num_steps: 128
      update_epochs: 10
      num_minibatches: 8
      lr: 3.0e-4

world_model:
  plugin: mlp
  ensemble:
    members: 5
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
  curve_episodes: 4
  params:
    episodes: 20
