"""Section ``sweep``: the throughput of one sweep program.

Throughput of one sharded sweep program: ``runner.run`` over the grid of :data:`SWEEP_BENCH` (the paper's
unsafe rewards, 6 points x 2 seeds, reduced sizes) on ``envs[0]``, in a subprocess with 1 and with 2
forced host devices (plus the default devices where the default backend is not the CPU): the first run
compiles; ``run_s`` is the median of ``repeats`` further runs' ``timing["run_s"]`` (training chunks
only: init, compilation and evaluation excluded), ``steps_per_s = env_steps / run_s`` counting every
point and seed.
"""

from __future__ import annotations

import statistics
import tempfile
from typing import Any

import jax

from mcpo_jax.bench.machine import device_description, peak_device_mib, peak_rss_mib
from mcpo_jax.config import Config
from mcpo_jax.runner.loop import run

#: A small sweep of the paper's unsafe rewards (6 points x 2 seeds = 12 rows: no padding on 1, 2, 3, 4 or 6
#: devices) at reduced sizes, so that each subprocess compiles and runs in about a minute on a CPU.
SWEEP_BENCH: dict[str, Any] = dict(algo="mcpo", unsafe_rewards=(0.0, -10.0, -100.0, -500.0, -1000.0, -5000.0),
                                   seeds=2, num_envs=64, num_steps=50, iterations=3, eval_episodes=16,
                                   host_devices=(1, 2),
                                   config=dict(n_heads=8, value_epochs=2, value_minibatches=4, cg_iters=5,
                                               line_search_steps=5))


def sweep_throughput(spec: dict[str, Any]) -> dict[str, Any]:
    """In this process: one ``runner.run`` over ``spec``'s grid on all devices (it compiles), then
    ``spec["repeats"]`` more of the same; ``steps_per_s`` counts the env steps of every point and seed of the
    training chunks (init, compilation and evaluation excluded), median over the repeats.

    Each ``runner.run`` builds its programs anew; so that the repeats load them instead of compiling again,
    JAX's persistent compilation cache is turned on in a temporary folder unless one is configured already
    (run this in a fresh process: JAX reads the setting at its first compile). ``spec["fast_compile"]``
    goes to ``runner.run`` (the tests use it)."""
    config = Config(algo=spec["algo"], num_envs=spec["num_envs"], num_steps=spec["num_steps"],
                    num_iterations=spec["iterations"], **spec["config"])

    def call() -> dict[str, Any]:
        return run(config, spec["env"], {}, grid={"unsafe_reward": list(spec["unsafe_rewards"])},
                          seeds=spec["seeds"], chunk=spec["iterations"], devices=None,
                          eval_episodes=spec.get("eval_episodes", 0), progress=False,
                          fast_compile=bool(spec.get("fast_compile", False)))

    with tempfile.TemporaryDirectory(prefix="mcpo-bench-cache-") as folder:
        if not jax.config.jax_compilation_cache_dir:
            jax.config.update("jax_compilation_cache_dir", folder)
            jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        first = call()
        runs = [call()["timing"] for _ in range(spec["repeats"])]
    run_s = statistics.median(t["run_s"] for t in runs)
    steps = first["timing"]["env_steps"]
    return {"env": spec["env"], "algo": spec["algo"], "device": device_description(),
            "devices": first["num_devices"], "points": len(spec["unsafe_rewards"]), "seeds": spec["seeds"],
            "rows": first["rows"], "env_steps": steps, "compile_s": first["timing"]["compile_s"],
            "repeat_compile_s": statistics.median(t["compile_s"] for t in runs),
            "first_run_s": first["timing"]["run_s"], "run_s": run_s, "steps_per_s": steps / run_s,
            "eval_s": first["timing"]["eval_s"], "peak_rss_mib": peak_rss_mib(),
            "peak_device_mib": peak_device_mib()}
