# AltruismPPO's alphas meta-optimised by a population: Tune's PopulationBasedTraining over four
# AltruismPPO trials on the default task (12 modules, a line into an L). Every 5 iterations the
# population is ranked on eq. (4), the mean over robots of the episode return
# (env_runners/global_return); the bottom quarter continues from a top member's checkpoint
# (weights and alphas) with each robot's alpha scaled by 1.2 or 0.8, or drawn anew (one in
# four), inside alpha_bounds. The Python twin is line_to_L_meta.py; a test checks that both
# build the same experiment.
#
#   rllib-altruism meta file tuned_examples/altruism_ppo/line_to_L_meta.yaml
#
# Each member stops at a mean congruence of 0.9 or after 30 minutes of its own training; two
# members train at a time on a 2-CPU machine (num_env_runners: 0, so a member takes one CPU),
# so the population takes about an hour. PPO settings as in line_to_L.yaml.
altruism_ppo_line_to_L_meta:
  run: AltruismPPO
  env: FreeformReconfig-v1
  stop:
    env_runners/congruence: 0.9
    time_total_s: 1800
  config:
    env_config:
      num_modules: 12
      pair: line_to_L
      max_steps: 120
    num_env_runners: 0                # each member samples in its own process: two at a time
    num_envs_per_env_runner: 20       # worlds stepped together (vector env)
    train_batch_size_per_learner: 4000  # env (world) steps per iteration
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
    initial_alpha: 0.5                # every member starts half-way altruistic
    alpha_bounds: [-0.95, 0.95]
    neighbour_signal: mean_field
    meta_lr: 0.01
  checkpoint_config:
    checkpoint_frequency: 5
    num_to_keep: 4                    # PBT exploits older checkpoints too: Tune warns at <= 2
  meta:
    population_size: 4
    perturbation_interval: 5          # iterations between two rankings
    quantile_fraction: 0.25           # one member of four exploits, one is exploited
    resample_probability: 0.25
    perturbation_factors: [1.2, 0.8]
    metric: env_runners/global_return
    meta_step: true                   # the gradient meta step also runs in every member
    initial_alphas: config
    synch: true
    seed: 0
