"""One runner for seeds and grids: chunked, checkpointed, resumable, over any number of devices.

``run(config, env_name, env_overrides, grid=..., seeds=...)`` trains every point of the Cartesian product of
``grid`` (e.g. ``{"unsafe_reward": [0, -500, -5000], "delta": [0.1, 0.2]}``) for ``seeds`` seeds; a plain
seed run is a run with an empty grid (:mod:`mcpo_jax.runner.spec`). The rows are split over devices in
blocks, each device mapping the one-row program over its rows (:class:`Rows`, :mod:`mcpo_jax.runner.devices`),
so a row's bits depend only on its config, env and seed: the same alone, beside other seeds, as the point of a
grid, on any number of devices or processes.

``run`` reads as the steps of a run:

1. :func:`mcpo_jax.runner.spec.plan_run`: every argument validated, the env and the static bundle built once,
   and the run's spec, before anything compiles;
2. the folder's lock (one writer per folder) and :func:`mcpo_jax.runner.spec.check_out`: resume a checkpoint
   of this run, refuse one of another run (unless ``force``);
3. :func:`start`: the rows on their devices (:class:`Rows`: their inputs and compiled programs), the state from
   the checkpoint or fresh;
4. :func:`train_chunks`: chunks of ``chunk`` updates, each saved (:func:`mcpo_jax.runner.folder.save_chunk`)
   and handed to the callbacks (the progress display is one); a chunk of K updates is the same scan as K steps
   of one scan, so a resumed run equals an uninterrupted one bit for bit;
5. :func:`finish`: the final evaluation (``eval_episodes > 0``: the stochastic policy of every row on
   ``eval_episodes`` episodes with every risk set to 0, ``task``, with the true risk, ``eval``, and the mean
   action at the true risk, ``mean``; keys split from ``fold_in(PRNGKey(seed0 + k), EVAL_SALT)`` at every
   point), the result, and the run folder's files
   (:mod:`mcpo_jax.runner.folder`). Only process 0 writes.

Ctrl-C stops at once and SIGTERM at the end of the chunk under way, each with :class:`Interrupted`
(:mod:`mcpo_jax.runner.stopping`).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Mapping, Sequence
from functools import partial
from pathlib import Path
from typing import Any

import jax
import numpy as np

from mcpo_jax.algo.evaluate import EVAL_FIELDS, eval_row
from mcpo_jax.algo.update import METRICS, init, policy, run_updates
from mcpo_jax.config import Config
from mcpo_jax.runner import checkpoint, distributed, folder, lock, stopping
from mcpo_jax.runner import devices as devices_lib
from mcpo_jax.runner.progress import Chunk, Progress
from mcpo_jax.runner.spec import Plan, check_out, plan_run
from mcpo_jax.runner.stopping import Interrupted

__all__ = ["run", "Chunk", "Interrupted"]


def run(config: Config, env_name: str, env_overrides: Mapping[str, Any] | None = None, *,
        grid: Mapping[str, Sequence[float]] | None = None, seeds: int = 10, seed0: int = 0,
        out: str | Path | None = None, chunk: int = 10, devices: int | Sequence[jax.Device] | None = None,
        vmap_rows: int = 1, eval_episodes: int = 0, force: bool = False, progress: bool = True,
        label: str | None = None, fast_compile: bool = False, callback: Callable[[Chunk], None] | None = None
        ) -> dict[str, Any]:
    """Train every point of ``grid`` x ``seeds`` seeds; see the module docstring.

    Returns a dict with ``axes`` (grid field names), ``grid`` (name -> values), ``shape`` (the grid's shape,
    ``()`` without a grid), ``seeds``, ``metrics`` (name -> ``[*shape, seeds, num_iterations]``), ``params``
    (final parameters, leaves ``[*shape, seeds, ...]``), with evaluation ``task`` and ``eval`` (name ->
    ``[*shape, seeds]``), ``timing`` (``compile_s``, ``run_s``, ``eval_s``, ``wall_s``, ``env_steps`` of the
    iterations run now, ``resumed_from``), ``spec``, ``config``, ``env``, ``env_params``, ``policy``
    (``policy(policy_params, obs)``: the distribution's parameters, ``(mean, log_std)`` for Box actions or
    ``(logits,)`` for Discrete ones), ``num_devices`` and ``rows``.

    ``devices``: ``None`` splits the rows over as many of ``jax.devices()`` as divide them, an integer over the
    first that many (rows padded to a multiple), or a list of devices. The layout does not change the results.
    ``vmap_rows`` (a speed option for accelerators): each device vmaps blocks of that many rows instead of
    running them one by one; the results then depend on it, so it is part of the run's identity.
    ``fast_compile`` compiles with XLA's backend optimisation off (:data:`mcpo_jax.runner.devices.FAST_COMPILE`):
    about half the compile time and several times the run time, for smoke runs; its results differ in the last
    bits, so it is part of the run's identity.

    ``callback(chunk)`` is called after every chunk with a :class:`Chunk` (the same data the progress display,
    ``metrics.csv`` and the ``--log`` writers get). With ``out``, process 0 holds ``out/.lock``
    (:mod:`mcpo_jax.runner.lock`) while it runs: a second run on the folder raises ``lock.FolderLocked`` naming
    the process. Ctrl-C raises :class:`Interrupted` (a ``KeyboardInterrupt``) with the iterations done;
    SIGTERM stops the run at the end of the current chunk, after its checkpoint, with :class:`Interrupted`
    (``signum`` 15).
    """
    plan = plan_run(config, env_name, env_overrides, grid, seeds=seeds, seed0=seed0, chunk=chunk,
                    eval_episodes=eval_episodes, vmap_rows=vmap_rows, fast_compile=fast_compile)
    devs = devices_lib.select_devices(devices, plan.rows)  # checked before the folder is locked or read
    out = Path(out) if out is not None else None
    if out is not None and out.exists() and not out.is_dir():
        raise ValueError(f"out must be a directory, but {out} is a file")
    writer = distributed.is_writer()
    with contextlib.ExitStack() as stack:
        if out is not None and writer:
            stack.enter_context(lock.hold(out))  # one writer per folder, before its checkpoint is read
        resume = check_out(out, plan, force)
        t_start = time.perf_counter()
        rows, state, metrics, done = start(plan, devs, out if resume else None)
        bar = Progress(plan.config.num_iterations, label or f"{plan.config.algo} {env_name} ({plan.rows} runs)",
                       progress and done < plan.config.num_iterations, initial=done)
        callbacks = [bar] if callback is None else [bar, callback]
        save = None  # with a folder, every process gathers the state after a chunk and process 0 writes it
        if out is not None:
            save = partial(folder.save_chunk, out, plan) if writer else lambda *args: None
        try:
            state, metrics, run_s = train_chunks(rows, state, metrics, done, save, callbacks, t_start)
        except Interrupted as stop:
            bar.close(stop.done)
            raise Interrupted(stop.done, stop.total, out, stop.signum) from None
        bar.close()
        result = finish(rows, state, metrics, run_s=run_s, resumed_from=done, t_start=t_start)
        if out is not None and writer:
            folder.write_outputs(out, result)
        return result


def start(plan: Plan, devices: Sequence[jax.Device], resume_from: Path | None
          ) -> tuple[Rows, list[Any], dict[str, np.ndarray], int]:
    """The rows on ``devices`` and where training starts: the state, the metrics so far (host, ``[rows,
    done]``) and ``done``, from ``resume_from``'s checkpoint (its shapes from a trace of init: nothing is
    computed to be thrown away) or fresh. Every process checks that the others start from the same point."""
    rows = Rows(plan, devices)
    if resume_from is None:
        state, metrics, done = rows.init(), {k: np.zeros((plan.rows, 0), np.float32) for k in METRICS}, 0
    else:
        meta = checkpoint.read_meta(resume_from / "checkpoint.npz")
        template = {"state": rows.state_shapes(),
                    "metrics": {k: np.zeros((plan.rows, int(meta["done"])), np.float32) for k in METRICS}}
        restored, meta = checkpoint.load(resume_from / "checkpoint.npz", template)
        state, done = devices_lib.put(rows.lay, restored["state"]), int(meta["done"])
        metrics = {k: np.asarray(v) for k, v in restored["metrics"].items()}
    distributed.agree_on_start(plan.spec, done)  # several processes: the same run, from the same iteration
    return rows, state, metrics, done


def train_chunks(rows: Rows, state: list[Any], metrics: dict[str, np.ndarray], done: int,
                 save: Callable[[Any, dict[str, np.ndarray], int], None] | None,
                 callbacks: Sequence[Callable[[Chunk], None]], t_start: float
                 ) -> tuple[list[Any], dict[str, np.ndarray], float]:
    """Chunks of updates up to ``num_iterations``: after each, ``save(host state, metrics, done)`` (the
    checkpoint and ``metrics.csv``, written together: a Ctrl-C waits for both), then every callback with the
    chunk's :class:`Chunk`. Returns the state, all the metrics and the training seconds. SIGTERM stops after the
    chunk under way, Ctrl-C at once, with :class:`Interrupted` (its ``out`` filled in by :func:`run`)."""
    plan, total, run_s = rows.plan, rows.plan.config.num_iterations, 0.0
    with stopping.sigterm_at_chunk_end() as stop_requested:
        try:
            while done < total:
                k = min(plan.chunk, total - done)
                state, m, chunk_s = rows.train(state, k)
                run_s += chunk_s
                with stopping.sigint_deferred():  # the checkpoint and metrics.csv of a chunk are written together
                    metrics = {name: np.concatenate([metrics[name], m[name]], axis=1) for name in METRICS}
                    done += k
                    if save is not None:
                        host = devices_lib.to_host(rows.lay, state)  # a collective: every process takes part
                        save(host, metrics, done)
                info = Chunk(start=done - k, done=done, total=total,
                             metrics={n: plan.grid_shape(m[n]) for n in METRICS}, axes=[a.name for a in plan.axes],
                             grid={a.name: a.values.tolist() for a in plan.axes}, seeds=plan.seeds,
                             seed0=plan.seed0, spec=plan.spec, env_steps=plan.rows * plan.config.batch_size * k,
                             run_s=chunk_s, wall_s=time.perf_counter() - t_start)
                for callback in callbacks:
                    callback(info)
                signum = distributed.any_signal(stop_requested())  # several processes stop at the same chunk
                if signum is not None and done < total:
                    raise Interrupted(done, total, None, signum)
        except Interrupted:
            raise
        except KeyboardInterrupt:
            raise Interrupted(done, total, None) from None
    return state, metrics, run_s


def finish(rows: Rows, state: list[Any], metrics: dict[str, np.ndarray], *, run_s: float, resumed_from: int,
           t_start: float) -> dict[str, Any]:
    """The final evaluation (when asked) and the result dict of :func:`run`."""
    plan = rows.plan
    ev, eval_s = rows.evaluate(state) if plan.eval_episodes else ({}, 0.0)
    params = devices_lib.to_host(rows.lay, [s.params for s in state])
    result: dict[str, Any] = {"axes": [a.name for a in plan.axes], "shape": plan.shape, "seeds": plan.seeds,
                              "grid": {a.name: a.values.tolist() for a in plan.axes}}
    result.update({part: {f: plan.grid_shape(ev[part][f]) for f in EVAL_FIELDS} for part in ev})
    result.update(
        metrics={k: plan.grid_shape(v) for k, v in metrics.items()},
        params=jax.tree_util.tree_map(plan.grid_shape, params),
        timing={"compile_s": rows.compile_s, "run_s": run_s, "eval_s": eval_s,
                "wall_s": time.perf_counter() - t_start,
                "env_steps": plan.rows * plan.config.batch_size * (plan.config.num_iterations - resumed_from),
                "resumed_from": resumed_from},
        spec=plan.spec, config=plan.config, env=plan.static.env, env_params=plan.env_params,
        policy=partial(policy, plan.static), num_devices=len(rows.lay.devices), rows=plan.rows)
    return result


class Rows:
    """The rows of ``plan`` laid out over ``devices`` (from :func:`mcpo_jax.runner.devices.select_devices`): every
    row's inputs placed on its device and the compiled per-row programs (init, a chunk of updates, the final
    evaluation), with their compile time.

    Each program is compiled once per device and chunk length (:func:`mcpo_jax.runner.devices.compile_rows`:
    every device maps the one-row program over its own rows), so a row's bits depend only on its config, env and
    seed. States live on the devices as one pytree per local device; ``devices.to_host(rows.lay, ...)`` brings
    any such value back as host arrays ``[rows, ...]`` (every process's rows in a multi-process run)."""

    def __init__(self, plan: Plan, devices: Sequence[jax.Device]):
        self.plan = plan
        self.keys_host, self.hp_host, self.ep_host = plan.inputs()
        self.lay = devices_lib.layout(devices, plan.rows, plan.vmap_rows)
        self.keys, self.hps, self.eps = (devices_lib.put(self.lay, x) for x in (self.keys_host, self.hp_host,
                                                                                  self.ep_host))
        self.options = devices_lib.FAST_COMPILE if plan.fast_compile else None
        self.compile_s = 0.0
        self._chunks: dict[int, Any] = {}

    def _compile(self, fn: Any, *parts: Any) -> Any:
        t = time.perf_counter()
        exe = devices_lib.compile_rows(self.lay, fn, *parts, options=self.options)
        self.compile_s += time.perf_counter() - t
        return exe

    def state_shapes(self) -> Any:
        """The shapes of the host training state ``[rows, ...]``, from a trace of ``init`` (nothing runs)."""
        first = lambda tree: jax.tree_util.tree_map(lambda x: x[0], tree)
        one = jax.eval_shape(partial(init, self.plan.static), self.keys_host[0], first(self.hp_host),
                             first(self.ep_host))
        return jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct((self.plan.rows,) + a.shape, a.dtype), one)

    def init(self) -> list[Any]:
        """Fresh training states of every row."""
        exe = self._compile(partial(init, self.plan.static), self.keys, self.hps, self.eps)
        return exe(self.keys, self.hps, self.eps)

    def train(self, state: list[Any], k: int) -> tuple[list[Any], dict[str, np.ndarray], float]:
        """``k`` updates of every row: the new states (on the devices), the metrics (host, ``[rows, k]``) and
        the seconds they took (the first chunk of a length compiles first, counted apart)."""
        if k not in self._chunks:
            def chunk(s: Any, hp: Any, ep: Any) -> Any:
                return run_updates(self.plan.static, hp, ep, s, k)

            self._chunks[k] = self._compile(chunk, state, self.hps, self.eps)
        t = time.perf_counter()
        state, metrics = zip(*self._chunks[k](state, self.hps, self.eps), strict=True)
        metrics = devices_lib.to_host(self.lay, metrics)
        return list(state), metrics, time.perf_counter() - t

    def evaluate(self, state: list[Any]) -> tuple[dict[str, dict[str, np.ndarray]], float]:
        """The final evaluation of every row (:func:`mcpo_jax.algo.evaluate.eval_row`), host arrays ``[rows]``,
        and its seconds (compilation apart)."""
        policies = [s.params["policy"] for s in state]
        exe = self._compile(partial(eval_row, self.plan.static, episodes=self.plan.eval_episodes), policies,
                            self.keys, self.eps)
        t = time.perf_counter()
        ev = devices_lib.to_host(self.lay, exe(policies, self.keys, self.eps))
        return ev, time.perf_counter() - t
