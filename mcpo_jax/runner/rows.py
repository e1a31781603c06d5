"""A run's rows on their devices: the static bundle, every row's inputs placed on its device, and the
compiled per-row programs (init, a chunk of updates, the final evaluation), with their compile time.

Each program is compiled once per device and chunk length (:func:`mcpo_jax.runner.devices.compile_rows`:
every device maps the one-row program over its own rows), so a row's bits depend only on its config, env and
seed. States live on the devices as one pytree per local device; :meth:`Rows.host` brings any such value
back as host arrays ``[rows, ...]`` (every process's rows in a multi-process run).
"""

from __future__ import annotations

import time
from functools import partial
from typing import Any

import jax
import numpy as np

import envs_jax
from mcpo_jax.algo.evaluate import eval_row
from mcpo_jax.algo.update import init, make_static, run_updates
from mcpo_jax.runner import devices as devices_lib
from mcpo_jax.runner.grid import grid_columns, row_inputs, seed_keys
from mcpo_jax.runner.spec import Plan

#: XLA compiler options of ``fast_compile``: backend (LLVM) optimisation off.
FAST_COMPILE = {"xla_backend_optimization_level": 0}


class Rows:
    """The rows of ``plan`` laid out by ``lay``; see the module docstring."""

    def __init__(self, plan: Plan, lay: devices_lib.Layout):
        env, self.env_params = envs_jax.make(plan.env_name, **plan.overrides)
        self.plan, self.lay = plan, lay
        self.static = make_static(plan.config, env, self.env_params)
        num_points = plan.rows // plan.seeds
        self.keys_host = np.tile(np.asarray(seed_keys(plan.seeds, plan.seed0)), (num_points, 1))
        self.hp_host, self.ep_host = row_inputs(plan.config.hyperparams(), self.env_params, plan.rows,
                                                grid_columns(plan.axes, plan.seeds))
        self.keys, self.hps, self.eps = (self.put(x) for x in (self.keys_host, self.hp_host, self.ep_host))
        self.options = FAST_COMPILE if plan.fast_compile else None
        self.compile_s = 0.0
        self._chunks: dict[int, Any] = {}

    def put(self, host: Any) -> list[Any]:
        """Host arrays ``[rows, ...]`` on the devices (padded), one pytree per local device."""
        return devices_lib.put(self.lay, host)

    def host(self, parts: Any) -> Any:
        """Per-device values as host arrays ``[rows, ...]`` (a collective in a multi-process run)."""
        return devices_lib.to_host(self.lay, parts)

    def _compile(self, fn: Any, *parts: Any) -> Any:
        t = time.perf_counter()
        exe = devices_lib.compile_rows(self.lay, fn, *parts, options=self.options)
        self.compile_s += time.perf_counter() - t
        return exe

    def state_shapes(self) -> Any:
        """The shapes of the host training state ``[rows, ...]``, from a trace of ``init`` (nothing runs)."""
        first = lambda tree: jax.tree_util.tree_map(lambda x: x[0], tree)
        one = jax.eval_shape(partial(init, self.static), self.keys_host[0], first(self.hp_host),
                             first(self.ep_host))
        return jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct((self.plan.rows,) + a.shape, a.dtype), one)

    def init(self) -> list[Any]:
        """Fresh training states of every row."""
        exe = self._compile(partial(init, self.static), self.keys, self.hps, self.eps)
        return exe(self.keys, self.hps, self.eps)

    def train(self, state: list[Any], k: int) -> tuple[list[Any], dict[str, np.ndarray], float]:
        """``k`` updates of every row: the new states (on the devices), the metrics (host, ``[rows, k]``) and
        the seconds they took (the first chunk of a length compiles first, counted apart)."""
        if k not in self._chunks:
            def chunk(s: Any, hp: Any, ep: Any) -> Any:
                return run_updates(self.static, hp, ep, s, k)

            self._chunks[k] = self._compile(chunk, state, self.hps, self.eps)
        t = time.perf_counter()
        state, metrics = zip(*self._chunks[k](state, self.hps, self.eps), strict=True)
        metrics = self.host(metrics)
        return list(state), metrics, time.perf_counter() - t

    def evaluate(self, state: list[Any]) -> tuple[dict[str, dict[str, np.ndarray]], float]:
        """The final evaluation of every row (:func:`mcpo_jax.algo.evaluate.eval_row`), host arrays ``[rows]``,
        and its seconds (compilation apart)."""
        policies = [s.params["policy"] for s in state]
        exe = self._compile(partial(eval_row, self.static, episodes=self.plan.eval_episodes), policies, self.keys,
                            self.eps)
        t = time.perf_counter()
        ev = self.host(exe(policies, self.keys, self.eps))
        return ev, time.perf_counter() - t
