"""Pure, jittable, vmappable safe-RL environments (gymnax style). Never imports ``mcpo_jax``."""

from __future__ import annotations

import difflib
from collections.abc import Callable
from typing import Any

from envs_jax.core import Box, Discrete, Env

_REGISTRY: dict[str, Callable[..., tuple[Env, Any]]] = {}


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
    """
    if not isinstance(name, str) or name not in _REGISTRY:
        by_lower = {n.lower(): n for n in registered()}
        hint = difflib.get_close_matches(str(name).lower(), list(by_lower), n=1)
        hint = [by_lower[h] for h in hint]
        extra = f" (did you mean {hint[0]!r}?)" if hint else ""
        raise ValueError(f"unknown env name {name!r}{extra}; valid names: {', '.join(registered())}")
    return _REGISTRY[name](**overrides)


def _register_builtin() -> None:
    from envs_jax import foraging, navigation

    for mod in (navigation, foraging):
        for env_name, factory in mod.REGISTRY.items():
            register(env_name, factory)


_register_builtin()

__all__ = ["Box", "Discrete", "Env", "make", "register", "registered"]
