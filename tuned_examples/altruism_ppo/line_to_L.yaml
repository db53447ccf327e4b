# AltruismPPO on the default task of FreeformReconfig-v1: 12 modules reconfigure from a line
# into an L (`line_to_L`, the library's default pair). The Python twin is line_to_L.py; a test
# checks that both build the same config.
#
#   rllib-altruism train file tuned_examples/altruism_ppo/line_to_L.yaml
#
# Stops at a mean episode congruence of 0.9 (the issue's target) or after one hour of training.
# Sized for a 2-CPU machine. The PPO settings are the IPPO search's best, as in every tuned
# example (benchmarks/learning_curve.py recorded its curves with the earlier ones: lr 3e-4,
# 6 epochs of minibatches of 2000, gamma 0.99, lambda 0.95).
altruism_ppo_line_to_L:
  run: AltruismPPO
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
    # AltruismPPO: each module starts half-way altruistic; one meta step per iteration moves
    # its alpha toward a higher global return, never beyond (-0.95, 0.95).
    initial_alpha: 0.5
    alpha_bounds: [-0.95, 0.95]
    neighbour_signal: mean_field
    meta_step: true
    meta_lr: 0.01
  checkpoint_config:
    checkpoint_frequency: 10
    num_to_keep: 3
