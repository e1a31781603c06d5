"""MCPO and CPO for safe RL in JAX (Masked Constrained Policy Optimization)."""
