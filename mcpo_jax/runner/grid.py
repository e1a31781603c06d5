"""The grid's former module path: the grid lives in :mod:`mcpo_jax.runner.spec`, beside the plan it is part of;
its public names stay importable here."""

from mcpo_jax.runner.spec import Axis, grid_columns, grid_points, row_inputs, seed_keys, validate_grid

__all__ = ["Axis", "grid_columns", "grid_points", "row_inputs", "seed_keys", "validate_grid"]
