"""The env contract: what CPO and MCPO need from an environment, checked before anything is compiled.

Any object with these members trains (an ``envs_jax.core.Env`` subclass is the easy way; see docs/envs.md):

* ``reset(key, params) -> (obs, state)``: ``obs`` a float vector of the observation space's shape.
* ``step(key, state, action, params) -> (obs, state, reward, cost, done, info)`` with auto-reset: when
  ``done``, ``obs`` and ``state`` already belong to a fresh episode. ``reward``, ``cost`` float scalars,
  ``done`` a bool scalar; ``info`` a dict with the bool scalars ``terminated`` (goal or unsafe end),
  ``truncated`` (time limit), ``unsafe`` (this transition entered the unsafe state: it also terminates the
  episode), ``goal`` (this transition reached the goal, if the task has one; else always False) and
  ``final_obs`` (the observation the episode ended in, for bootstrapping truncations). Further keys are
  allowed and ignored.
* ``observation_space(params)``: a ``Box`` of shape ``(obs_dim,)``; its bounds may be infinite (the
  observations are then normalised by running statistics).
* ``action_space(params)``: a ``Box`` of shape ``(act_dim,)`` (Gaussian policy) or a ``Discrete(n)``
  (categorical policy).
* ``default_params``: the params pytree ``step`` and ``reset`` take; its numeric leaves can be swept.
* ``max_steps``: the episode length limit (an int >= 1); evaluation runs episodes of at most this length.

Optional: ``name`` (for messages; default the class name), ``risk_free(params) -> params`` (the task
without its risk, for the paper's task performance; without it a params field among :data:`RISK_FIELDS`
set to 0, or else evaluation at zero risk reports that the env has no risk-free variant instead of a
number), ``static_options()`` (what identifies a run besides the params: :func:`static_options`),
``with_time(state, t)`` (``Config.stagger_starts``) and ``trajectory(act, params, start)`` (paths).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from envs_jax.core import Box, Discrete

INFO_KEYS = ("terminated", "truncated", "unsafe", "goal", "final_obs")
METHODS = ("reset", "step", "observation_space", "action_space")


#: Params fields that hold a task's risk: set to 0, they give its risk-free variant (:func:`risk_free`).
RISK_FIELDS = ("rho", "risk", "risks", "patch_risk")


def _unwrapped(env: Any) -> Any:
    # an EpisodeStats wrapper's env (not env.unwrapped: an adapter's is the foreign env)
    return getattr(env, "_env", env) if type(env).__name__ == "EpisodeStats" else env


def has_risk_free(env: Any, env_params: Any) -> bool:
    """Whether ``env`` has a risk-free variant for the paper's task performance: a ``risk_free(params)`` method,
    or a params field among :data:`RISK_FIELDS`."""
    env = _unwrapped(env)
    return callable(getattr(env, "risk_free", None)) or any(hasattr(env_params, f) for f in RISK_FIELDS)


def risk_free(env_params: Any, env: Any = None) -> Any:
    """``env_params`` of the task without its risk: ``env.risk_free(env_params)`` when ``env`` defines it,
    else every risk field set to 0 (rho for navigation, the patch risks for foraging)."""
    base = _unwrapped(env)
    if callable(getattr(base, "risk_free", None)):
        return base.risk_free(env_params)
    changes = {f: jnp.zeros_like(jnp.asarray(getattr(env_params, f))) for f in RISK_FIELDS
               if hasattr(env_params, f)}
    if not changes:
        raise ValueError(f"{env_name(base) if base is not None else type(env_params).__name__} has no risk-free "
                         f"variant: define risk_free(params) on the env or a params field among "
                         f"{', '.join(RISK_FIELDS)} (docs/envs.md)")
    return env_params.replace(**changes)


def static_options(env: Any) -> dict[str, Any]:
    """The env's static options that make two runs different runs: ``env.static_options()`` where the env defines
    it (every ``envs_jax.core.Env`` does), else its ``max_steps``."""
    fn = getattr(env, "static_options", None)
    return dict(fn()) if callable(fn) else {"max_steps": getattr(env, "max_steps", None)}


def env_name(env: Any) -> str:
    return str(getattr(env, "name", type(env).__name__))


def check_env(env: Any, params: Any = None) -> tuple[Box, Box | Discrete]:
    """Check ``env`` (with ``params``, default ``env.default_params``) against the contract above by tracing
    ``reset`` and ``step`` (``jax.eval_shape``: nothing runs); returns the observation and action spaces.
    Raises ``ValueError`` naming everything that is missing or has the wrong shape."""
    name = env_name(env)
    missing = [m for m in METHODS if not callable(getattr(env, m, None))]
    if not hasattr(env, "default_params"):
        missing.append("default_params")
    max_steps = getattr(env, "max_steps", None)
    if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
        missing.append(f"max_steps (an int >= 1, got {max_steps!r})")
    if missing:
        raise ValueError(f"env {name} does not meet the env contract (docs/envs.md): missing or invalid "
                         f"{', '.join(missing)}")
    if params is None:
        params = env.default_params
    elif type(params) is not type(env.default_params):
        raise ValueError(f"env_params must be {type(env.default_params).__name__} (the params of {name}), "
                         f"got {type(params).__name__}")
    obs_space, act_space = env.observation_space(params), env.action_space(params)
    problems = []
    if not isinstance(obs_space, Box) or len(obs_space.shape) != 1:
        problems.append(f"observation_space must be a Box of shape (obs_dim,), got {obs_space!r}")
    if not (isinstance(act_space, Discrete) and act_space.n >= 2
            or isinstance(act_space, Box) and len(act_space.shape) == 1):
        problems.append(f"action_space must be a Box of shape (act_dim,) or a Discrete(n >= 2), got {act_space!r}")
    if problems:
        raise ValueError(f"env {name}: {'; '.join(problems)}")
    key = jax.random.PRNGKey(0)
    try:
        obs, state = jax.eval_shape(env.reset, key, params)
    except Exception as err:  # noqa: BLE001 - whatever the user's reset raises, say where it came from
        raise ValueError(f"env {name}: reset(key, params) failed to trace: {err}") from err
    if obs.shape != obs_space.shape:
        problems.append(f"reset returns obs of shape {obs.shape}, the observation space has {obs_space.shape}")
    if isinstance(act_space, Discrete):
        action = jax.ShapeDtypeStruct((), jnp.int32)
    else:
        action = jax.ShapeDtypeStruct(act_space.shape, jnp.float32)
    try:
        out = jax.eval_shape(env.step, key, state, action, params)
    except Exception as err:  # noqa: BLE001
        raise ValueError(f"env {name}: step(key, state, action, params) failed to trace: {err}") from err
    if not isinstance(out, tuple) or len(out) != 6:
        n = len(out) if isinstance(out, tuple) else type(out).__name__
        raise ValueError(f"env {name}: step must return (obs, state, reward, cost, done, info), got {n} values"
                         + (" (a gymnax env? wrap it with envs_jax.from_gymnax)" if n == 5 else ""))
    obs2, _, reward, cost, done, info = out
    for what, x in (("reward", reward), ("cost", cost), ("done", done)):
        if getattr(x, "shape", None) != ():
            problems.append(f"step's {what} must be a scalar, got shape {getattr(x, 'shape', None)}")
    if obs2.shape != obs_space.shape:
        problems.append(f"step returns obs of shape {obs2.shape}, the observation space has {obs_space.shape}")
    if not isinstance(info, dict):
        problems.append(f"step's info must be a dict, got {type(info).__name__}")
    else:
        absent = [k for k in INFO_KEYS if k not in info]
        if absent:
            problems.append(f"step's info lacks {', '.join(absent)}")
        for k in ("terminated", "truncated", "unsafe", "goal"):
            if k in info and (info[k].shape != () or info[k].dtype != jnp.bool_):
                problems.append(f"info[{k!r}] must be a bool scalar, got {info[k].dtype}{list(info[k].shape)}")
        if "final_obs" in info and info["final_obs"].shape != obs_space.shape:
            problems.append(f"info['final_obs'] must have the observation's shape {obs_space.shape}, "
                            f"got {info['final_obs'].shape}")
    if problems:
        raise ValueError(f"env {name} does not meet the env contract (docs/envs.md): {'; '.join(problems)}")
    return obs_space, act_space
