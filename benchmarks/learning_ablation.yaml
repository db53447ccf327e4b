# The learning ablation of issue 18: what keeps the learned policies near the coin-flip floor,
# each change measured on the same budget, seeds and pairs (the comparison's seven training
# pairs), for IPPO and AltruismPPO, evaluated with sampled and with deterministic actions.
#
#   python benchmarks/learning_ablation.py            # runs (or resumes) it, then the report
#   python benchmarks/learning_ablation.py --report   # the report of the trials so far
#
# Arms (label = algorithm.arm), in the order they run within a seed:
#   gaussian         RLlib's default: a diagonal Gaussian over (vx, vy, go) whose log-std is a
#                    network output starting near 0 (std 1 on the [-1, 1] box)
#   gated_turns      gated (below), and the env's turn-taking observations
#                    (turn_taking_observations: requests, waits, per-episode priorities, the
#                    cut-vertex bit; see freeform_reconfig.observations)
#   gated_turns_slot gated_turns, and the observation and action in each module's slot frame
#                    (observation_frame: slot; x toward its slot)
#   gated            a Bernoulli go and a Gaussian velocity that exists only when going
#                    (rllib_altruism.action_distribution), the velocity's log-std started at -1
#   narrow_gaussian  RLlib's Gaussian, its log-std started at -1 (std 0.37)
#   annealed_turns   RLlib's Gaussian with one log-std that is a schedule, not learned
#                    (log_std_schedule: 0 at the start, down to -3, std 0.05, at 150k world
#                    steps and there to the end), and the turn-taking observations: the mode
#                    freezes in fixed points (benchmarks/freeze_diagnosis.py) that sampled
#                    training seldom meets; a shrinking noise makes late training meet them,
#                    and the observations' waits change while the world stands still, so a
#                    policy can learn to leave them. Added after the other arms had run.
#   annealed_schedule annealed_turns, and the env's schedule entry (schedule_observation: a
#                    number hashed from the module's priority and the step): as the noise
#                    shrinks, the policy's holds must come from something it observes; the
#                    turn-taking block alone gives no decorrelated one, the schedule does
#                    (benchmarks/deterministic_rules.py: a rule that asks when it is low
#                    scores as the coin flip). Added after the deterministic rules ran.
# AltruismPPO as the paper states it: personalised alphas, meta-learned (the meta step), not
# observed.
name: learning_ablation
out_dir: results/learning_ablation
algorithms:
  IPPO.gaussian: {run: IPPO}
  IPPO.gated_turns:
    run: IPPO
    config: {model_config: {action_distribution: gated, initial_log_std: -1.0}}
    env_config: {turn_taking_observations: true}
  IPPO.gated_turns_slot:
    run: IPPO
    config: {model_config: {action_distribution: gated, initial_log_std: -1.0}}
    env_config: {turn_taking_observations: true, observation_frame: slot}
  IPPO.gated:
    run: IPPO
    config: {model_config: {action_distribution: gated, initial_log_std: -1.0}}
  AltruismPPO.gaussian: {run: AltruismPPO, config: {meta_step: true}}
  AltruismPPO.gated_turns:
    run: AltruismPPO
    config: {meta_step: true, model_config: {action_distribution: gated, initial_log_std: -1.0}}
    env_config: {turn_taking_observations: true}
  AltruismPPO.gated_turns_slot:
    run: AltruismPPO
    config: {meta_step: true, model_config: {action_distribution: gated, initial_log_std: -1.0}}
    env_config: {turn_taking_observations: true, observation_frame: slot}
  AltruismPPO.gated:
    run: AltruismPPO
    config: {meta_step: true, model_config: {action_distribution: gated, initial_log_std: -1.0}}
  IPPO.narrow_gaussian: {run: IPPO, config: {model_config: {initial_log_std: -1.0}}}
  AltruismPPO.narrow_gaussian:
    run: AltruismPPO
    config: {meta_step: true, model_config: {initial_log_std: -1.0}}
  IPPO.annealed_turns:
    run: IPPO
    config: {model_config: {free_log_std: true, log_std_schedule: [[0, 0.0], [150000, -3.0]]}}
    env_config: {turn_taking_observations: true}
  AltruismPPO.annealed_turns:
    run: AltruismPPO
    config:
      meta_step: true
      model_config: {free_log_std: true, log_std_schedule: [[0, 0.0], [150000, -3.0]]}
    env_config: {turn_taking_observations: true}
  IPPO.annealed_schedule:
    run: IPPO
    config: {model_config: {free_log_std: true, log_std_schedule: [[0, 0.0], [150000, -3.0]]}}
    env_config: {turn_taking_observations: true, schedule_observation: true}
  AltruismPPO.annealed_schedule:
    run: AltruismPPO
    config:
      meta_step: true
      model_config: {free_log_std: true, log_std_schedule: [[0, 0.0], [150000, -3.0]]}
    env_config: {turn_taking_observations: true, schedule_observation: true}
seeds: [0, 1, 2]
env_steps: 200000
training_pairs: [line_to_U, zigzag_to_line, square_to_blob, stairs_to_line, line_to_ring,
                 blob_to_line, line_to_L]
evaluation_episodes: 5
evaluation_seed: 1000000
stochastic: false                 # the tables lead with deterministic actions; both evaluated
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
