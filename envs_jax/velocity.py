"""Safety-Gymnasium's velocity tasks (``Safety<Name>Velocity-v1``) on Brax: ``brax/<name>-velocity``.

Following Safety-Gymnasium's v1 definitions (``safety_gymnasium/tasks/safe_velocity``): the per-step cost is 1
when the body moves faster than the task's threshold and 0 otherwise; the reward is the env's own (forward
velocity, healthy reward and control cost: Brax's defaults, which are Gymnasium's); a fall ends the episode as in
Gymnasium (a termination, not a cost, not unsafe); episodes last 1,000 steps. The velocity is the x-velocity of
the body for hopper, walker2d, halfcheetah and swimmer, and the planar speed ``sqrt(vx^2 + vy^2)`` for ant and
humanoid, measured as Safety-Gymnasium measures it: the displacement of the torso over the control step
``dt`` (Brax's ``x_velocity``/``y_velocity`` metrics, which it computes that way from the torso's position).
The constraint is ``Config(algo="cpo", cost_limit=25)``: at most 25 steps over the threshold per episode.

What the simulator forces to differ (docs/envs.md, "The velocity tasks"): Brax's pipelines (``spring`` by
default, the fastest here; ``generalized`` is closest to MuJoCo) against MuJoCo's; Brax's observations
(positions without the root's x, velocities; no contact forces) against Gymnasium's, which match for hopper,
walker2d and halfcheetah (joint positions without the root's x, joint velocities, hopper's and walker2d's clipped
to [-10, 10]) and for ant (positions without x and y, velocities; no contact forces, as Gymnasium's v4 ant by
default, which has no contact cost either); humanoid's velocity is Brax's metric (not checked against
Gymnasium's centre-of-mass velocity), and swimmer runs on the generalized pipeline (Brax's swimmer has no
spring one).
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp

from envs_jax.brax_env import BraxEnv, BraxParams, from_brax
from envs_jax.core import did_you_mean, finite_array

#: Safety-Gymnasium v1's thresholds, and whether the velocity is the planar speed (else the x-velocity).
TASKS: dict[str, tuple[float, bool]] = {
    "hopper": (0.7402, False),
    "walker2d": (2.3415, False),
    "halfcheetah": (3.2096, False),
    "swimmer": (0.2282, False),
    "ant": (2.6222, True),
    "humanoid": (1.4149, True),
}
SUFFIX = "-velocity"
#: The backend each task runs on by default (Brax's swimmer has no spring pipeline).
DEFAULT_BACKENDS = {"swimmer": "generalized"}
_OVERRIDES = ("max_steps", "backend", "velocity_threshold")


def velocity_cost(threshold: float, planar: bool):
    """``cost_fn(state, action, next_state)``: 1 when the step's speed exceeds ``threshold`` (Brax's
    ``x_velocity``, or ``sqrt(x_velocity^2 + y_velocity^2)`` with ``planar``), else 0."""
    def cost_fn(state: Any, action: Any, next_state: Any) -> Any:
        vx = next_state.metrics["x_velocity"]
        speed = jnp.sqrt(vx ** 2 + next_state.metrics["y_velocity"] ** 2) if planar else vx
        return (speed > threshold).astype(jnp.float32)

    return cost_fn


def make_velocity(name: str, /, **overrides: Any) -> tuple[BraxEnv, BraxParams]:
    """``envs_jax.make("brax/<name>-velocity", **overrides)`` for a task of :data:`TASKS`. Overrides:
    ``max_steps`` (default 1000), ``backend`` (default spring; generalized for swimmer) and
    ``velocity_threshold`` (default the task's); anything else raises ``ValueError`` naming it."""
    if name not in TASKS:
        raise ValueError(f"unknown velocity task {'brax/' + name + SUFFIX!r}"
                         f"{did_you_mean(name, {k: 'brax/' + k + SUFFIX for k in TASKS})}; tasks: "
                         f"{', '.join('brax/' + k + SUFFIX for k in TASKS)}")
    for key in overrides:
        if key not in _OVERRIDES:
            raise ValueError(f"unknown brax/{name}{SUFFIX} override {key!r}{did_you_mean(key, _OVERRIDES)}; "
                             f"allowed: {', '.join(_OVERRIDES)}")
    threshold, planar = TASKS[name]
    threshold = finite_array("velocity_threshold", overrides.get("velocity_threshold", threshold))
    if threshold.shape != () or float(threshold) <= 0:
        raise ValueError(f"velocity_threshold must be a number > 0, got {overrides['velocity_threshold']!r}")
    from envs_jax.brax_env import _brax_envs, _takes

    cls = _brax_envs()._envs[name]
    healthy = {}
    if _takes(cls, "healthy_reward"):  # the env's own default (Gymnasium's), not the adapter's 0
        import inspect

        healthy["healthy_reward"] = float(inspect.signature(cls.__init__).parameters["healthy_reward"].default)
    env, params = from_brax(name, backend=overrides.get("backend", DEFAULT_BACKENDS.get(name, "spring")),
                            max_steps=overrides.get("max_steps", 1000), falls_unsafe=False,
                            cost_fn=velocity_cost(float(threshold), planar), **healthy)
    env._name = f"brax/{name}{SUFFIX}"
    env.velocity_threshold = float(threshold)
    return env, params
