"""Speed of the Gymnasium face: single-env `step` from Python, and `make_vec` with 256
environments, in env steps per second; plus highway-env's `merge-v0` in the same run when
highway-env is installed (one of its steps simulates 1 s, one of ours 0.1 s: both rates and the
ratio per simulated second are printed). Not a test: run it by hand.

    python bench/peers/python_speed.py
"""

import time

import gymnasium
import numpy as np

import confmerge


def single(seconds=3.0):
    env = gymnasium.make("confmerge/RampMerge-v0").unwrapped  # no wrappers: the raw step
    env.reset(seed=0)
    action = np.array([0.3, -1.0])
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for _ in range(1000):
            _, _, term, trunc, _ = env.step(action)
            steps += 1
            if term or trunc:
                env.reset()
    return steps / (time.perf_counter() - start)


def vectorised(n=256, seconds=3.0):
    env = gymnasium.make_vec("confmerge/RampMerge-v0", num_envs=n)
    env.reset(seed=0)
    actions = np.tile([0.3, -1.0], (n, 1))
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for _ in range(20):
            env.step(actions)
            steps += n
    return steps / (time.perf_counter() - start)


def highway(seconds=5.0):
    try:
        import highway_env  # noqa: F401
    except ImportError:
        return None
    env = gymnasium.make("merge-v0")
    env.reset(seed=0)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        steps += 1
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - start)


if __name__ == "__main__":
    s = single()
    v = vectorised()
    print(f"confmerge single env: {s:,.0f} steps/s ({s * 0.1:,.0f} simulated s/s)")
    print(f"confmerge make_vec(256): {v:,.0f} env-steps/s ({v * 0.1:,.0f} simulated s/s)")
    h = highway()
    if h is None:
        print("highway-env not installed: pip install highway-env for the side-by-side figure")
    else:
        print(f"highway-env merge-v0: {h:,.1f} steps/s ({h:,.1f} simulated s/s)")
        print(f"ratio per step: single {s / h:,.0f}x, vectorised {v / h:,.0f}x; per simulated second: single {0.1 * s / h:,.0f}x, vectorised {0.1 * v / h:,.0f}x")
