"""Render the README's picture: the scripted floor policy reconfiguring a line into a T.

    python docs/make_readme_picture.py  # writes docs/reconfiguration.gif
"""

from pathlib import Path

import numpy as np

import freeform_reconfig
from freeform_reconfig.policies import scripted_policy
from freeform_reconfig.render import write_movie

FRAME_EVERY = 3  # keep the GIF small: every third step
HOLD_LAST = 10  # frames to linger on the final configuration


PICTURE = Path(__file__).with_name("reconfiguration.gif")


def main(path=PICTURE):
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


if __name__ == "__main__":
    main()
