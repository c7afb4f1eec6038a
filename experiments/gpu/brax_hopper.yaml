# The Brax Hopper study at the paper's scale, for a GPU (not run on this project's 2-core
# CPU: its agents alone are 5e7 env steps per seed). Table 1: 2e6 transitions; Table 7's
# Hopper column for the agent (lr 3e-4, 512 envs, 5e7 steps, 4 minibatches, entropy 0,
# grad norm 0.5, no LR annealing) and for the behaviour PPO (to 1e7 steps: the paper does
# not give the curation budget; raise it until the last checkpoints are converged);
# Figure 6's ratios and samplers, 5 seeds, 50 real episodes. The CPU-sized study is
# experiments/study/brax_hopper.yaml.
name: gpu-brax-hopper
seed: 0

env:
  plugin: brax
  params:
    env_id: hopper

dataset:
  plugin: curated
  params:
    transitions: 2000000
    checkpoints: 10
    ppo:
      total_timesteps: 10000000
      num_envs: 512
      num_steps: 64
      update_epochs: 4
      num_minibatches: 4
      lr: 3.0e-4
      ent_coef: 0.0
      anneal_lr: false

world_model:
  plugin: mlp
  ensemble:
    members: 10
  params:
    hidden_sizes: [256, 256, 256, 256]
    max_steps: 500000

sampler:
  plugin: dr

agent:
  plugin: ppo_rnn
  params:
    total_timesteps: 50000000
    num_envs: 512
    num_steps: 64
    num_minibatches: 4
    lr: 3.0e-4
    ent_coef: 0.0
    max_grad_norm: 0.5
    anneal_lr: false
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
