# CoPO (Peng et al. 2021: advantage cos(phi) A + sin(phi) A_nb with one meta-learned LCF
# distribution phi for all modules) on the default task of FreeformReconfig-v1: 12 modules
# reconfigure from a line into an L, with the PPO settings of the AltruismPPO example.
# The Python twin is line_to_L.py; a test checks that both build the same config.
#
#   rllib-altruism train file tuned_examples/copo/line_to_L.yaml
#
# Stops at a mean episode congruence of 0.9 or after one hour of training (2-CPU machine).
copo_line_to_L:
  run: CoPO
  env: FreeformReconfig-v1
  stop:
    env_runners/congruence: 0.9
    time_total_s: 3600
  config:
    env_config:
      num_modules: 12
      pair: line_to_L
      max_steps: 120                  # the farthest module arrives well within 120 steps
    num_env_runners: 1                # one CPU samples, the other learns
    num_envs_per_env_runner: 20       # worlds stepped together (vector env): one 200-step call
    train_batch_size_per_learner: 4000  # env steps per iteration (x 12 modules = rows)
    # PPO: the IPPO search's best (benchmarks/results/ppo_search/), as in every tuned example
    minibatch_size: 1000
    num_epochs: 10
    lr: 0.00025383519597864846
    entropy_coeff: 0.0
    clip_param: 0.3
    gamma: 0.98
    lambda: 0.99
    vf_loss_coeff: 0.5
    model_config: {fcnet_hiddens: [128, 128]}
    # CoPO: the LCF starts selfish (mean 0) with CoPO's own spread (0.1, in units of pi/2);
    # its meta step (on by default for CoPO) uses the same step size as AltruismPPO's alpha.
    initial_lcf_mean: 0.0
    initial_lcf_std: 0.1
    meta_lr: 0.01
  checkpoint_config:
    checkpoint_frequency: 10
    num_to_keep: 3
