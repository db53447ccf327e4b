"""Render the README's picture, docs/reconfiguration.gif.

    python docs/make_readme_picture.py CHECKPOINT [--pair line_to_L]
        # a trained policy completing a pair the scripted floor does not: the same as
        # rllib-altruism render CHECKPOINT --pair line_to_L --out docs/reconfiguration.gif
    python docs/make_readme_picture.py
        # until such a checkpoint is committed: the scripted floor on line_to_T

The scripted floor stalls at 0.75 on line_to_L (its rolling end wedges beside its neighbour),
so a trained policy that completes line_to_L shows what learning adds.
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
    parser.add_argument("--pair", default="line_to_L")
    parser.add_argument("--seed", default="0")
    args = parser.parse_args(argv)
    if args.checkpoint is None:
        scripted_picture()
        return 0
    from rllib_altruism.cli import main as cli

    render = ["render", args.checkpoint, "--pair", args.pair, "--seed", args.seed]
    return cli([*render, "--out", str(PICTURE)])


if __name__ == "__main__":
    sys.exit(main())
