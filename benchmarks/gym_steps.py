"""The Gymnasium environment's step rate on the paper case (``python -m benchmarks.gym_steps``).

Each repeat runs whole episodes with a fixed action in one process (the compiled root search
loaded first); the step time is that of ``env.step`` alone, the reset's (a new scenario drawn,
its world built) is timed apart, and the rate with resets counts both. Medians over repeats,
with their range.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

__all__ = ["measure"]

MODES = ("setpoints", "prices", "price_offset")


def measure(action: str = "setpoints", episodes: int = 20, repeats: int = 5, overrides=()) -> dict:
    from benchmarks.cold_start import load_compiled_search
    from evsim.gym.env import EvsimEnv

    load_compiled_search()
    env = EvsimEnv(["output.figures=false", *overrides], action=action)
    lo, hi = env.action_space.low, env.action_space.high
    fixed = (np.full(lo.shape, 30.0, dtype=np.float32) if action == "prices"
             else (lo + hi).astype(np.float32) / 2 + (hi - lo).astype(np.float32) / 4)
    env.reset(seed=0)  # warm: imports, the first scenario
    step_ms, reset_ms, rate = [], [], []
    for rep in range(repeats):
        t_step = t_reset = 0.0
        n = 0
        for e in range(episodes):
            t0 = time.perf_counter()
            env.reset(seed=rep * episodes + e)
            t_reset += time.perf_counter() - t0
            done = False
            t0 = time.perf_counter()
            while not done:
                done = env.step(fixed)[2]
                n += 1
            t_step += time.perf_counter() - t0
        step_ms.append(1e3 * t_step / n)
        reset_ms.append(1e3 * t_reset / episodes)
        rate.append(n / (t_step + t_reset))
    return {"case": f"gym env, {action}, paper case", "action": action, "steps": n,
            "step_ms": statistics.median(step_ms), "step_ms_min": min(step_ms), "step_ms_max": max(step_ms),
            "steps_per_s": 1e3 / statistics.median(step_ms), "reset_ms": statistics.median(reset_ms),
            "steps_per_s_with_resets": statistics.median(rate)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.gym_steps", description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--action", choices=MODES, action="append")
    args = ap.parse_args(argv)
    print("| action | step [ms] | steps/s | reset [ms] | steps/s with resets |")
    print("| --- | --- | --- | --- | --- |")
    for mode in args.action or ["setpoints"]:
        r = measure(mode, args.episodes, args.repeats)
        print(f"| {mode} | {r['step_ms']:.3f} [{r['step_ms_min']:.3f}-{r['step_ms_max']:.3f}] | "
              f"{r['steps_per_s']:.0f} | {r['reset_ms']:.1f} | {r['steps_per_s_with_resets']:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
