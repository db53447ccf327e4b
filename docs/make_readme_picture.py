"""Render the README's picture, docs/reconfiguration.gif.

    python docs/make_readme_picture.py CHECKPOINT [--pair zigzag_to_line] [--seed S]
        # a trained policy completing a pair the scripted floor does not: the same as
        # rllib-altruism render CHECKPOINT --pair zigzag_to_line --stochastic --seed S \
        #     --out docs/reconfiguration.gif
    python docs/make_readme_picture.py
        # without a checkpoint: the scripted floor on line_to_T

The scripted floor reaches 0.58 on zigzag_to_line and never completes it
(benchmarks/results/floors.json), so a trained policy that completes it shows what learning
adds. The policy acts as PPO trained it, with sampled actions (with the mode the learned
policies freeze: the frozen tail in benchmarks/results/learning_ablation/).
"""

import argparse
import sys
from pathlib import Path

import numpy as np

import freeform_reconfig
from freeform_reconfig.policies import scripted_policy
from freeform_reconfig.render import write_movie

FRAME_EVERY = 3  # keep the scripted GIF small: every third step
HOLD_LAST = 10  # frames to linger on the final configuration

PICTURE = Path(__file__).with_name("reconfiguration.gif")


def scripted_picture(path=PICTURE):
    env = freeform_reconfig.parallel_env(pair="line_to_T", render_mode="rgb_array", max_steps=150)
    observations, _ = env.reset(seed=0)
    frames = [env.render()]
    while env.agents:
        observations, *_ = env.step(scripted_policy(observations))
        if env.steps % FRAME_EVERY == 0:
            frames.append(env.render())
    frames += [frames[-1]] * HOLD_LAST
    write_movie([np.asarray(f) for f in frames], path, fps=12)
    print(f"wrote {path} ({len(frames)} frames)")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", nargs="?", help="a trial or checkpoint folder")
    parser.add_argument("--pair", default="zigzag_to_line")
    parser.add_argument("--seed", default="0")
    args = parser.parse_args(argv)
    if args.checkpoint is None:
        scripted_picture()
        return 0
    from rllib_altruism.studies.cli import main as cli

    render = ["render", args.checkpoint, "--pair", args.pair, "--seed", args.seed, "--stochastic"]
    return cli([*render, "--out", str(PICTURE)])


if __name__ == "__main__":
    sys.exit(main())
