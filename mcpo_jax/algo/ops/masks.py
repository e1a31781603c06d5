"""Small array conventions shared by the estimators: masks from bool or float flags, a float result dtype."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike


def as_mask(x: ArrayLike) -> jax.Array:
    """A bool mask from a bool or float array (non-zero is True)."""
    x = jnp.asarray(x)
    return x if x.dtype == jnp.bool_ else x != 0


def float_dtype(*xs: jax.Array) -> jnp.dtype:
    """The common dtype of ``xs`` if it is a float type, else the default float type."""
    dtype = jnp.result_type(*xs)
    return dtype if jnp.issubdtype(dtype, jnp.floating) else jnp.result_type(float)
