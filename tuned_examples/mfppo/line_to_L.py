"""MFPPO on the default task of FreeformReconfig-v1: 12 modules, a line into an L.

The Python twin of ``line_to_L.yaml`` beside it (a test checks that both build the same
config); the comments there say why each setting has its value. Run::

    python tuned_examples/mfppo/line_to_L.py [--stop JSON] [--config JSON] [--dry-run]
"""

import sys

import rllib_altruism  # noqa: F401 -- registers FreeformReconfig-v1 and the algorithms
from rllib_altruism import MFPPOConfig
from rllib_altruism.callbacks import CONGRUENCE
from rllib_altruism.studies.commands import run_script

config = (
    MFPPOConfig()
    .environment(
        "FreeformReconfig-v1",
        env_config={"num_modules": 12, "pair": "line_to_L", "max_steps": 120},
    )
    .env_runners(num_env_runners=1)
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
    )
    .rl_module(model_config={"fcnet_hiddens": [128, 128]})
)
stop = {f"env_runners/{CONGRUENCE}": 0.9, "time_total_s": 3600}
checkpoint_config = {"checkpoint_frequency": 10, "num_to_keep": 3}

if __name__ == "__main__":
    sys.exit(run_script(config, stop, name="mfppo_line_to_L", checkpoint_config=checkpoint_config))
