# The README's main job: AltruismPPO on 12 modules reconfiguring a zigzag into a line
# (`zigzag_to_line`). Holding still scores 0.50 here (six modules must move, past each other)
# and no floor completes it (the best reaches 0.58), so a first run shows the swarm
# coordinating; line_to_L.yaml beside it is the easy reference (hold still 0.75). The Python
# twin is zigzag_to_line.py; a test checks that both build the same config.
#
#   rllib-altruism train file tuned_examples/altruism_ppo/zigzag_to_line.yaml
#
# Stops at a mean episode congruence of 0.9 or after one hour of training. With these
# settings two runs under env v1 stopped after 21 and 26 iterations (84k and 104k world steps),
# at 0.91 and 0.90 mean congruence with 52% and 33% of their last iteration's episodes
# completed (benchmarks/results/main_job/).
altruism_ppo_zigzag_to_line:
  run: AltruismPPO
  env: FreeformReconfig-v1
  stop:
    env_runners/congruence: 0.9
    time_total_s: 3600
  config:
    env_config:
      num_modules: 12
      pair: zigzag_to_line
      max_steps: 200                  # the floors' episode length for this pair
    num_env_runners: 1                # one CPU samples, the other learns
    num_envs_per_env_runner: 20       # worlds stepped together (vector env)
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
