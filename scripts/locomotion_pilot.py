"""What the locomotion delta is chosen from: ``python scripts/locomotion_pilot.py --out results/locomotion``.

For ``brax/hopper``, ``brax/walker2d`` and ``brax/ant`` (falling unsafe, episodes of 1,000 steps):

* a still policy (zero actions) and lightly noisy ones (Gaussian actions of std 0.1 and 0.3), 128 episodes each:
  how often they fall;
* short unconstrained trainings (delta 0.001: the bound 0.999 never binds): CPO with the same rewards as the
  constrained runs (no healthy reward, unsafe reward 0) and CPO with Brax's hand-tuned healthy reward 1, each
  2 seeds x 100 iterations of 256 envs x 100 steps: the final fall probability (mean of the last 10 iterations)
  and forward progress.

Writes ``pilot.json`` and ``pilot.md`` (atomically) under ``--out``; every number the experiment's delta is
justified with comes from them.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

TASKS = ("hopper", "walker2d", "ant")
NOISE = (0.0, 0.1, 0.3)
EPISODES = 128
ITERATIONS, SEEDS, ENVS, STEPS = 100, 2, 256, 100


def still_and_noisy(task: str) -> dict[str, float]:
    import jax
    import jax.numpy as jnp

    import envs_jax
    from mcpo_jax.algo.evaluate import evaluate

    env, params = envs_jax.make(f"brax/{task}")
    dim = env.action_space(params).shape[0]
    out = {}

    # a Gaussian "policy" of mean 0 and std p (its parameters): one compiled program for every std; std 0 is the
    # still policy (a std of 1e-6)
    def policy(p, obs):
        return jnp.zeros(obs.shape[:-1] + (dim,)), jnp.broadcast_to(jnp.log(jnp.maximum(p, 1e-6)),
                                                                    obs.shape[:-1] + (dim,))

    falls = jax.jit(lambda std, k: jnp.mean(evaluate(env, params, policy, std, k, num_episodes=EPISODES)["unsafe"]
                                            .astype(jnp.float32)))
    for std in NOISE:
        out[f"std {std:g}"] = float(falls(jnp.float32(std), jax.random.PRNGKey(7)))
        print(f"{task} noise std {std:g}: fall probability {out[f'std {std:g}']:.3f}", file=sys.stderr, flush=True)
    return out


def unconstrained(task: str, healthy: float) -> dict[str, float]:
    import numpy as np

    from mcpo_jax import Config, run
    from mcpo_jax.experiments.claims import finite_mean
    from mcpo_jax.experiments.paper import Run, forward_progress
    from mcpo_jax.experiments.stored import final_values

    overrides = {"healthy_reward": healthy, "unsafe_reward": 0.0}
    config = Config(algo="cpo", num_envs=ENVS, num_steps=STEPS, num_iterations=ITERATIONS, delta=0.001)
    t = time.perf_counter()
    res = run(config, f"brax/{task}", overrides, seeds=SEEDS, progress=False)
    metrics = forward_progress({k: np.asarray(v) for k, v in res["metrics"].items()},
                               Run("p", "cpo", f"brax/{task}", tuple(overrides.items()), 0.001))
    last = {k: finite_mean(v) for k, v in final_values(metrics, window=10,  # the experiments' final rule
                                                       names=("unsafe_prob", "progress", "episode_length")).items()}
    last.update(wall_s=time.perf_counter() - t, env_steps_per_s=res["timing"]["env_steps"] / res["timing"]["run_s"])
    print(f"{task} unconstrained CPO, healthy reward {healthy:g}: {last}", file=sys.stderr, flush=True)
    return last


def _row(task: str, d: dict[str, dict[str, float]]) -> list[str]:
    """A task's row of ``pilot.md``: how often each policy falls, and the unconstrained runs' progress."""
    sn, u0, u1 = d["still_and_noisy"], d["unconstrained_no_healthy"], d["unconstrained_healthy"]
    return [task, f"{sn['std 0']:.3f}", f"{sn['std 0.1']:.3f}", f"{sn['std 0.3']:.3f}",
            f"{u0['unsafe_prob']:.3f}, {u0['progress']:.0f}", f"{u1['unsafe_prob']:.3f}, {u1['progress']:.0f}"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="results/locomotion")
    parser.add_argument("--host-devices", type=int, default=2)
    args = parser.parse_args()
    from mcpo_jax.runner.devices import use_host_devices

    use_host_devices(args.host_devices)
    from mcpo_jax.atomic import atomic_write_text
    from mcpo_jax.report.markdown import table
    from mcpo_jax.report.provenance import provenance

    data = {"tasks": {}, "settings": {"noise_episodes": EPISODES, "iterations": ITERATIONS, "seeds": SEEDS,
                                      "envs": ENVS, "steps": STEPS}, "provenance": provenance()}
    for task in TASKS:
        data["tasks"][task] = {"still_and_noisy": still_and_noisy(task),
                               "unconstrained_no_healthy": unconstrained(task, 0.0),
                               "unconstrained_healthy": unconstrained(task, 1.0)}
    out = Path(args.out)
    atomic_write_text(out / "pilot.json", json.dumps(data, indent=1))
    lines = ["# Locomotion pilot: how often each task falls", "",
             f"`python scripts/locomotion_pilot.py --out {out}`; fall probabilities over 1,000-step episodes.", ""]
    lines += table(("task", "still (zero actions)", "noise std 0.1", "noise std 0.3",
                    "unconstrained CPO, no healthy reward (fall, progress)",
                    "unconstrained CPO, healthy reward 1 (fall, progress)"),
                   [_row(task, d) for task, d in data["tasks"].items()])
    lines += ["", f"Training: {SEEDS} seeds x {ITERATIONS} iterations of {ENVS} envs x {STEPS} steps, delta 0.001 "
              "(the bound never binds); the mean of the last 10 iterations.", ""]
    atomic_write_text(out / "pilot.md", "\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
