"""The former home of :data:`FAST_COMPILE`, which lives in :mod:`mcpo_jax.runner.devices` beside the compile
it configures (the rows' programs are :class:`mcpo_jax.runner.loop.Rows`); the name stays importable here."""

from mcpo_jax.runner.devices import FAST_COMPILE

__all__ = ["FAST_COMPILE"]
