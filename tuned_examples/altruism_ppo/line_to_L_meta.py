"""AltruismPPO's alphas meta-optimised by Tune's population-based training on ``line_to_L``.

The Python twin of ``line_to_L_meta.yaml`` beside it (a test checks that both build the same
experiment); the comments there say why each setting has its value. Run::

    python tuned_examples/altruism_ppo/line_to_L_meta.py [--stop JSON] [--config JSON]
        [--population-size N] [--dry-run]
"""

import sys

import rllib_altruism  # noqa: F401 -- registers FreeformReconfig-v1 and the algorithms
from rllib_altruism import AltruismPPOConfig
from rllib_altruism.callbacks import CONGRUENCE
from rllib_altruism.studies.commands import run_meta_script
from rllib_altruism.studies.meta import GLOBAL_RETURN_METRIC, MetaSettings

config = (
    AltruismPPOConfig()
    .environment(
        "FreeformReconfig-v1",
        env_config={"num_modules": 12, "pair": "line_to_L", "max_steps": 120},
    )
    .env_runners(num_env_runners=0, num_envs_per_env_runner=20)
    .training(
        train_batch_size_per_learner=4000,
        # PPO: the IPPO search's best (benchmarks/results/ppo_search/)
        minibatch_size=1000,
        num_epochs=10,
        lr=0.00025383519597864846,
        entropy_coeff=0.0,
        clip_param=0.3,
        gamma=0.98,
        lambda_=0.99,
        vf_loss_coeff=0.5,
        initial_alpha=0.5,
        alpha_bounds=[-0.95, 0.95],
        neighbour_signal="mean_field",
        meta_lr=0.01,
    )
    .rl_module(model_config={"fcnet_hiddens": [128, 128]})
)
stop = {f"env_runners/{CONGRUENCE}": 0.9, "time_total_s": 1800}
checkpoint_config = {"checkpoint_frequency": 5, "num_to_keep": 4}
meta = MetaSettings(
    population_size=4,
    perturbation_interval=5,
    quantile_fraction=0.25,
    resample_probability=0.25,
    perturbation_factors=[1.2, 0.8],
    metric=GLOBAL_RETURN_METRIC,
    meta_step=True,
    initial_alphas="config",
    synch=True,
    seed=0,
)

if __name__ == "__main__":
    sys.exit(
        run_meta_script(
            config,
            stop,
            meta,
            name="altruism_ppo_line_to_L_meta",
            checkpoint_config=checkpoint_config,
        )
    )
