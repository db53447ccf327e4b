# The paper's Figure 1 (mean congruence and conflict rate) for the four
# algorithms, over 3 seeds, with the same budget, network and PPO settings, on pairs where
# cooperation can matter (holding still scores 0.50 on line_to_U, zigzag_to_line and
# square_to_blob, 0.17 on stairs_to_line, 0.00 on line_to_ring, 0.33 on blob_to_line), plus
# line_to_L as the easy reference (0.75). Evaluated on those pairs, on held-out pairs never
# trained on (comparison_held_out_pairs.yaml, made by make_held_out_pairs.py) and at 16 and 24
# modules (random pairs), beside the hold-still, random and scripted floors.
#
#   rllib-altruism compare tuned_examples/comparison.yaml           # first run
#   rllib-altruism compare tuned_examples/comparison.yaml --resume  # after an interruption
#   rllib-altruism compare tuned_examples/comparison.yaml --dry-run # check it, list the trials
#
# Results: benchmarks/results/comparison/ (comparison.md, comparison.json, *.png, trials/).
# Budget: 500,000 world steps per trial; the table states it. The committed (v0) run sampled one
# world per EnvRunner, two trials at a time: a trial trained 26-56 min (435 min over the 12) and
# its evaluation took about 20 min more. The family now samples 20 worlds per EnvRunner by
# default (benchmarks/results/train_throughput_comparison.json: 4.4x this file's old speed).
name: comparison
out_dir: ../benchmarks/results/comparison   # relative to this file, as held_out_pairs_file
algorithms:
  # AltruismPPO's regime: the gradient meta step with alpha in the observation, the best
  # single-run regime of benchmarks/meta_alpha.py when this run started (its first seed on
  # line_to_U; populations cost P times the steps and could not fit this budget).
  AltruismPPO: {config: {meta_step: true, alpha_in_observation: true}}
  # CoPO as in its reference: LCF meta-learned, drawn per robot and episode, observed.
  CoPO: {config: {meta_step: true}}
  MFPPO: {}
  IPPO: {}
seeds: [0, 1, 2]
env_steps: 500000
training_pairs: [line_to_U, zigzag_to_line, square_to_blob, stairs_to_line, line_to_ring,
                 blob_to_line, line_to_L]
held_out_pairs_file: comparison_held_out_pairs.yaml
module_counts: [12, 16, 24]
evaluation_episodes: 10
evaluation_seed: 1000000
# The tables lead with sampled actions, as PPO trains them; every trial is also evaluated with
# the mode of its actions (deterministic), reported beside them.
stochastic: true
floors: [hold_still, random, scripted, greedy, coin_flip, coin_flip_best]
env_config:
  max_steps: 200                  # the floors' default episode length for these pairs
config:                           # the tuned examples' PPO settings, for all four
  num_env_runners: 1              # one CPU samples, the other learns
  train_batch_size_per_learner: 4000
  minibatch_size: 2000
  num_epochs: 6
  lr: 0.0003
  gamma: 0.99
  lambda: 0.95
  model_config: {fcnet_hiddens: [128, 128]}
