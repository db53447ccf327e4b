"""The README's main job: AltruismPPO on 12 modules reconfiguring a zigzag into a line.

The Python twin of ``zigzag_to_line.yaml`` beside it (a test checks that both build the same
config); the comments there say why each setting has its value and what a run reaches. Run::

    python tuned_examples/altruism_ppo/zigzag_to_line.py [--stop JSON] [--config JSON]
        [--dry-run] [--resume]
"""

import sys

import rllib_altruism  # noqa: F401 -- registers FreeformReconfig-v1 and the algorithms
from rllib_altruism import AltruismPPOConfig
from rllib_altruism.callbacks import CONGRUENCE
from rllib_altruism.studies.commands import run_script

config = (
    AltruismPPOConfig()
    .environment(
        "FreeformReconfig-v1",
        env_config={"num_modules": 12, "pair": "zigzag_to_line", "max_steps": 200},
    )
    .env_runners(num_env_runners=1, num_envs_per_env_runner=20)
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
        meta_step=True,
        meta_lr=0.01,
    )
    .rl_module(model_config={"fcnet_hiddens": [128, 128]})
)
stop = {f"env_runners/{CONGRUENCE}": 0.9, "time_total_s": 3600}
checkpoint_config = {"checkpoint_frequency": 10, "num_to_keep": 3}

if __name__ == "__main__":
    name = "altruism_ppo_zigzag_to_line"
    sys.exit(run_script(config, stop, name=name, checkpoint_config=checkpoint_config))
