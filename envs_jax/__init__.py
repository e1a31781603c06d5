"""Pure, jittable, vmappable safe-RL environments (gymnax style). Never imports ``mcpo_jax``."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from envs_jax.brax_env import from_brax, make_brax
from envs_jax.core import Box, Discrete, Env, did_you_mean
from envs_jax.gymnax_env import from_gymnax, make_gymnax, to_gymnax
from envs_jax.velocity import SUFFIX as VELOCITY_SUFFIX
from envs_jax.velocity import make_velocity

_REGISTRY: dict[str, Callable[..., tuple[Env, Any]]] = {}
#: Name prefixes ``make`` dispatches to the adapters (``gymnax/CartPole-v1``, ``brax/hopper``).
GYMNAX_PREFIX = "gymnax/"
BRAX_PREFIX = "brax/"
ADAPTER_PREFIXES = (GYMNAX_PREFIX, BRAX_PREFIX)


def register(name: str, factory: Callable[..., tuple[Env, Any]]) -> None:
    """Register ``factory(**overrides) -> (env, params)`` under ``name``."""
    _REGISTRY[name] = factory


def registered() -> list[str]:
    """The names ``make`` accepts."""
    return sorted(_REGISTRY)


def make(name: str, **overrides: Any) -> tuple[Env, Any]:
    """``env, params = make(name, **overrides)``.

    Overrides may name any field of the env's params (numeric, traceable) or a static option of the
    env (for example ``max_steps``, ``random_start``). Unknown names or bad values raise ``ValueError``
    naming the field and what is allowed, before anything is compiled.

    Besides the names of :func:`registered`, ``gymnax/<id>`` wraps a gymnax env
    (:func:`envs_jax.gymnax_env.make_gymnax`, overrides ``unsafe_reward``, ``max_steps``, ...) and
    ``brax/<name>`` a Brax env with falling unsafe (:func:`envs_jax.brax_env.make_brax`, overrides
    ``unsafe_reward``, ``max_steps``, ``healthy_reward``, ``backend``) and ``brax/<name>-velocity`` one of
    Safety-Gymnasium's velocity tasks (:func:`envs_jax.velocity.make_velocity`: a per-step cost for speeding,
    falls a plain termination; ``hopper``, ``walker2d``, ``halfcheetah``, ``swimmer``, ``ant``,
    ``humanoid``); they need the optional extras
    ``mcpo-jax[gymnax]`` and ``mcpo-jax[brax]``. ``module.path:factory`` imports ``module.path`` and calls
    its ``factory(**overrides) -> (env, params)``: a user's own env by name, also on the command line
    (``mcpo train --env my_envs:make_ledge``) and in a run's saved spec.
    """
    if isinstance(name, str) and name.startswith(GYMNAX_PREFIX) and name not in _REGISTRY:
        return make_gymnax(name[len(GYMNAX_PREFIX):], **overrides)
    if isinstance(name, str) and name.startswith(BRAX_PREFIX) and name.endswith(VELOCITY_SUFFIX):
        return make_velocity(name[len(BRAX_PREFIX):-len(VELOCITY_SUFFIX)], **overrides)
    if isinstance(name, str) and name.startswith(BRAX_PREFIX) and name not in _REGISTRY:
        return make_brax(name[len(BRAX_PREFIX):], **overrides)
    if isinstance(name, str) and ":" in name and name not in _REGISTRY:
        return _from_module(name, overrides)
    if not isinstance(name, str) or name not in _REGISTRY:
        extra = did_you_mean(str(name).lower(), {n.lower(): n for n in registered()})
        raise ValueError(f"unknown env name {name!r}{extra}; valid names: {', '.join(registered())}, "
                         f"or {GYMNAX_PREFIX}<gymnax id> (e.g. gymnax/CartPole-v1, needs the gymnax extra) or "
                         f"{BRAX_PREFIX}<Brax env> (e.g. brax/hopper, needs the brax extra), or module.path:factory")
    return _REGISTRY[name](**overrides)


def _from_module(name: str, overrides: dict[str, Any]) -> tuple[Env, Any]:
    """``module.path:factory`` -> ``factory(**overrides)``; a bad name raises ``ValueError`` naming it."""
    import importlib

    module_name, _, attr = name.partition(":")
    try:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError:
            # As `python -m` does (the `mcpo` script does not): the current folder is searched too.
            import os
            import sys

            if os.getcwd() in sys.path:
                raise
            sys.path.insert(0, os.getcwd())
            module = importlib.import_module(module_name)
    except ImportError as err:
        raise ValueError(f"env name {name!r}: cannot import module {module_name!r} ({err})") from None
    factory = getattr(module, attr, None)
    if not callable(factory):
        raise ValueError(f"env name {name!r}: module {module_name!r} has no callable {attr!r}")
    return factory(**overrides)


def _register_builtin() -> None:
    from envs_jax import foraging, navigation

    for mod in (navigation, foraging):
        for env_name, factory in mod.REGISTRY.items():
            register(env_name, factory)


_register_builtin()

__all__ = ["Box", "Discrete", "Env", "from_brax", "from_gymnax", "make", "register", "registered", "to_gymnax"]
