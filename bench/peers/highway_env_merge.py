"""highway-env peer of `cargo bench -p confmerge-env --bench env_step`: `merge-v0` stepped with
a constant action (IDLE), resetting when an episode ends, timed in rounds. Prints the median
env steps/s and simulated vehicle-seconds per second (one merge-v0 step simulates
1 / policy_frequency seconds of every vehicle on the road, counted each step), the unit of
DESIGN.md section 7. Run it right after the Rust benchmark: this machine's speed swings by 2x
between phases, so only figures measured side by side make a ratio.

    pip install highway-env && python bench/peers/highway_env_merge.py [--rounds 5] [--seconds 4]

`confmerge env-speed --python <python with highway-env>` alternates rounds of this script
(`--quiet`: prints only the two medians) with rounds of our env and prints the ratio.
"""

import argparse
import statistics
import time

import gymnasium
import highway_env  # noqa: F401  (registers merge-v0)

parser = argparse.ArgumentParser()
parser.add_argument("--rounds", type=int, default=5)
parser.add_argument("--seconds", type=float, default=4.0)
parser.add_argument("--quiet", action="store_true", help="print only '<steps/s> <vehicle-s/s>'")
args = parser.parse_args()

env = gymnasium.make("merge-v0")
env.reset(seed=0)
base = env.unwrapped
step_seconds = 1.0 / base.config["policy_frequency"]
IDLE = 1  # DiscreteMetaAction: 0 LANE_LEFT, 1 IDLE, 2 LANE_RIGHT, 3 FASTER, 4 SLOWER

steps_per_s, vehicle_s_per_s = [], []
seed = 0
for _ in range(args.rounds):
    steps, vehicle_steps, start = 0, 0, time.perf_counter()
    while time.perf_counter() - start < args.seconds:
        _, _, term, trunc, _ = env.step(IDLE)
        steps += 1
        vehicle_steps += len(base.road.vehicles)
        if term or trunc:
            seed += 1
            env.reset(seed=seed)
    elapsed = time.perf_counter() - start
    steps_per_s.append(steps / elapsed)
    vehicle_s_per_s.append(vehicle_steps * step_seconds / elapsed)

if args.quiet:
    print(f"{statistics.median(steps_per_s)} {statistics.median(vehicle_s_per_s)}")
else:
    print(
        f"highway-env merge-v0: median {statistics.median(steps_per_s):.1f} env steps/s, "
        f"{statistics.median(vehicle_s_per_s):.1f} simulated vehicle-seconds/s "
        f"(rounds: {', '.join(f'{v:.0f}' for v in vehicle_s_per_s)} vehicle-s/s)"
    )
