# The paper's Figure 1 (mean congruence and conflict rate) for the four algorithms, under the
# protocol below (v2), written before any trial of it ran.
#
#   rllib-altruism compare tuned_examples/comparison.yaml           # first run
#   rllib-altruism compare tuned_examples/comparison.yaml --resume  # after an interruption
#   rllib-altruism compare tuned_examples/comparison.yaml --dry-run # check it, list the trials
#
# Results: benchmarks/results/comparison_v2/ (comparison.md, comparison.json, *.png, trials/).
# benchmarks/results/comparison/ holds the v0 run of an earlier version of this file (3 seeds,
# sampled headline), kept until this run is complete.
#
# PROTOCOL v2 (fixed 2026-12-22 at 09:35 UTC, before any of its trials; a change after its
# first trial makes a new version, and says why). Why v2: v1 (commit df67998) said the IPPO
# search's best settings replace the tuned examples' if the search ran before v1's first trial;
# it ran after two (AltruismPPO and CoPO, seed 0), and the issue asks for its settings for all
# four. v2 is v1 with those settings; v1's two trials stay in git history, not in v2's results.
# * Question: does AltruismPPO, as the paper defines it, reconfigure better than IPPO, MFPPO
#   and CoPO on the same budget and PPO settings, and by how much does each beat the best floor
#   on each pair?
# * Env: FreeformReconfig-v1 with its defaults: the paper's reward (eq. (1), no conflict
#   penalty), its observation and action (no turn-taking block, world frame), distributed
#   termination, slot re-sharing; 12 modules, 200 steps (scaled with N off the training size).
# * Algorithms (one row each, 8 seeds):
#   - AltruismPPO: personalised alphas (one per robot), started at 0.5, meta-learned by the
#     first-order meta step after every PPO update, not observed: the paper's statement.
#   - CoPO: its reference (decisionforce/CoPO): the LCF meta-learned, drawn per robot and
#     episode, observed.
#   - MFPPO: the mean-field critic; IPPO: independent PPO, the policy shared.
#   Variants (extra rows, 8 seeds each, all reported): AltruismPPO.alpha_observed (alpha in the
#   observation, v0's regime) and AltruismPPO.fixed_alpha (alpha 0.5 for all, no meta step:
#   altruism without the meta-learning). The Tune population is not a row: it costs its
#   population size times the budget (benchmarks/meta_alpha.py compares it).
# * PPO settings: one set for all rows (config below): the best of the IPPO search
#   (benchmarks/results/ppo_search/ppo_search.md: 16 settings on the ablation's IPPO.gaussian
#   arm, ASHA to 200k world steps, one seed each, ranked by training congruence), taken as its
#   top row whatever the other algorithms do with it. RLlib's Gaussian action distribution:
#   the learning ablation (benchmarks/learning_ablation.yaml, 200k world steps) found no change
#   of distribution or observation that beats the best floor with deterministic actions for
#   IPPO and AltruismPPO alike, so none is kept.
# * Budget: 300,000 world steps per trial (the ablation's AltruismPPO curves still rise at
#   200k). Seeds 0-7; each seed is one unit of analysis. Trials run one at a time.
# * Evaluation: every trial with the mode of its actions (deterministic, as a robot deploys
#   it: the tables lead with it) and with sampled actions, on the same episode seeds, both
#   reported everywhere: 10 episodes per pair on the training pairs, on the held-out pairs
#   (comparison_held_out_pairs.yaml), on the training shapes scaled to 16 and 24 modules and on
#   random pairs of 12, 16 and 24 modules.
# * Floors: hold still, random, scripted, greedy, the coin flip (p = 0.5) and the best coin
#   flip per pair (coin_flip_best); each policy is judged per pair against the best of them.
#   Reference (not a floor): the centralised planner (benchmarks/results/planner.json) with the
#   rolling-path lower bound on time, in the per-pair tables.
# * Statistics: per table, each row against AltruismPPO: difference of the means with Welch's
#   t interval and the bootstrap interval over seeds, Welch's p and the exact permutation p,
#   Hedges' g; every p Holm-corrected over the table's cells, the uncorrected one beside it.
#   The README's wording follows the corrected p, whichever way it falls.
name: comparison
out_dir: ../benchmarks/results/comparison_v2   # relative to this file, as held_out_pairs_file
algorithms:
  AltruismPPO: {config: {meta_step: true}}
  CoPO: {config: {meta_step: true}}
  MFPPO: {}
  IPPO: {}
  AltruismPPO.alpha_observed: {run: AltruismPPO, config: {meta_step: true, alpha_in_observation: true}}
  AltruismPPO.fixed_alpha: {run: AltruismPPO, config: {meta_step: false, initial_alpha: 0.5}}
seeds: [0, 1, 2, 3, 4, 5, 6, 7]
env_steps: 300000
training_pairs: [line_to_U, zigzag_to_line, square_to_blob, stairs_to_line, line_to_ring,
                 blob_to_line, line_to_L]
held_out_pairs_file: comparison_held_out_pairs.yaml
module_counts: [12, 16, 24]
evaluation_episodes: 10
evaluation_seed: 1000000
stochastic: false                 # the tables lead with deterministic actions; both evaluated
floors: [hold_still, random, scripted, greedy, coin_flip, coin_flip_best]
env_config:
  max_steps: 200                  # the floors' default episode length for these pairs
config:                           # the IPPO search's best PPO settings, for all rows
  num_env_runners: 1              # one CPU samples, the other learns
  train_batch_size_per_learner: 4000
  minibatch_size: 1000
  num_epochs: 10
  lr: 0.00025383519597864846
  entropy_coeff: 0.0
  clip_param: 0.3
  gamma: 0.98
  lambda: 0.99
  vf_loss_coeff: 0.5
  model_config: {fcnet_hiddens: [128, 128]}
