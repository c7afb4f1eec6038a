# The Brax HalfCheetah study at the paper's scale, for a GPU (not run on this project's
# 2-core CPU). Table 1: 2e6 transitions; Table 7's HalfCheetah column for the agent (lr 1e-3,
# 5e7 steps, entropy 0.003, grad norm 1.0, LR annealed) except its 16 envs x 64 minibatches:
# powerkit's recurrent PPO splits minibatches along the env axis (each keeps whole sequences),
# so 64 minibatches need at least 64 envs. The behaviour PPO runs to 2e7 steps (the paper does
# not give the curation budget; on a CPU it was still improving at 1e6). Figure 7's ratios
# and samplers, 5 seeds, 50 real episodes. The CPU-sized study is
# experiments/study/brax_halfcheetah.yaml.
name: gpu-brax-halfcheetah
seed: 0

env:
  plugin: brax
  params:
    env_id: halfcheetah

dataset:
  plugin: curated
  params:
    transitions: 2000000
    checkpoints: 10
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
  plugin: mlp
  ensemble:
    members: 10
  # Brax spaces are unbounded: keep imagined states in the data's box (+10% each side),
  # or one member's error runs a rollout off to returns of -10M (measured 2026-12-18).
  data_bounds_margin: 0.1
  # Start imagined episodes at any dataset state: the models are wrong in the ~30 steps
  # after a reset (the cheetah dropping onto the ground, 3% of rows), where episode starts
  # would put every imagined episode (open-loop error by episode step, docs/results.md).
  start_states: all
  # Table 2's HalfCheetah model, 10 hidden layers of 256: on the CPU the 3 x 200 members underfit
  # (Table 3: 20x the paper's train error at 100%) and every member lets the agents run out of
  # poses the real cheetah cannot leave (docs/results.md, sixth sitting); this is the lever left.
  params:
    hidden_sizes: [256, 256, 256, 256, 256, 256, 256, 256, 256, 256]
    max_steps: 500000

sampler:
  plugin: dr

agent:
  plugin: ppo_rnn
  params:
    total_timesteps: 50000000
    num_envs: 64
    num_steps: 64
    num_minibatches: 64
    lr: 1.0e-3
    ent_coef: 0.003
    max_grad_norm: 1.0
    log_chunks: 50

evaluate:
  plugin: real_env
  seeds: 5
  curve_episodes: 16
  params:
    episodes: 50

sweep:
  sampler.plugin: [wm, dr, dr_step, dr_prob, plr, plr_pvl]
  dataset.params.ratio: [1, 5, 10, 20, 50, 100]
  include:
    - {agent.plugin: ppo_online, sampler.plugin: dr, dataset.params.ratio: 100}
