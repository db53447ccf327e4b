# The learning ablation's telling arm, trained three times as long (600k world steps): does
# the deterministic gap close as the go gate sharpens with training (the gated arms' entropy
# still falls at 200k), and does the level rise? Same settings, pairs and evaluation as
# learning_ablation.yaml.
#
#   python benchmarks/learning_ablation.py --file benchmarks/learning_long.yaml --only "*_seed0"
name: learning_long
out_dir: results/learning_long
algorithms:
  AltruismPPO.gated_turns:
    run: AltruismPPO
    config: {meta_step: true, model_config: {action_distribution: gated, initial_log_std: -1.0}}
    env_config: {turn_taking_observations: true}
  IPPO.gated_turns:
    run: IPPO
    config: {model_config: {action_distribution: gated, initial_log_std: -1.0}}
    env_config: {turn_taking_observations: true}
seeds: [0, 1, 2]                  # a comparison has at least 3; seed 0 runs first (--only)
env_steps: 600000
training_pairs: [line_to_U, zigzag_to_line, square_to_blob, stairs_to_line, line_to_ring,
                 blob_to_line, line_to_L]
evaluation_episodes: 5
evaluation_seed: 1000000
stochastic: false
env_config:
  max_steps: 200
config:                           # the comparison's PPO settings, on the batched worlds
  num_env_runners: 1
  num_envs_per_env_runner: 20
  train_batch_size_per_learner: 4000
  minibatch_size: 2000
  num_epochs: 6
  lr: 0.0003
  gamma: 0.99
  lambda: 0.95
  model_config: {fcnet_hiddens: [128, 128]}
