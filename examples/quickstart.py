# %% [markdown]
# # mcpo-jax quickstart: MCPO on LakeWorld
#
# This notebook trains MCPO (Masked Constrained Policy Optimization) on **LakeWorld** on a CPU in under two
# minutes, then plots the learning curves and the policy's vector field.
#
# LakeWorld (paper Section 5.1): a point agent moves from (-4.5, 4.5) to the goal (4.5, -4.5) in the square
# [-5, 5]^2. Crossing the lake (a disc of radius 3 at the origin) for a length D ends the episode in the
# unsafe state with probability 1 - (1 - rho)^D (rho = 0.25), paying the unsafe reward (-500) and cost 1.
# The constraint asks for P(unsafe) <= 1 - delta = 0.8: the straight line (risk 0.82) is just too risky, so
# the best safe path cuts a chord just off the centre.
#
# `examples/quickstart.py` is this notebook as a script (`python examples/build_notebook.py` rebuilds the
# notebook from it). The tests run it with `MCPO_QUICKSTART_FAST=1`, which shrinks the run to seconds.

# %% [markdown]
# ## Install
#
# The next cell installs mcpo-jax into this kernel's Python from the repository the notebook is in (the folder
# above `examples/`), unless it is installed already. Elsewhere, run `pip install -e .` in a clone first.

# %%
import importlib.util
import subprocess
import sys
from pathlib import Path

if importlib.util.find_spec("mcpo_jax") is None:
    repo = Path(__file__).resolve().parents[1] if "__file__" in globals() else Path.cwd().parent
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "-e", str(repo)], check=True)
import mcpo_jax

print("mcpo-jax", mcpo_jax.__version__)

# %%
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

import envs_jax
from envs_jax.navigation import straight_path_risk
from mcpo_jax import Config, run
from mcpo_jax.algo.evaluate import deterministic_trajectory, evaluate, vector_field
from mcpo_jax.report.plots import PALETTE, draw_regions, learning_curves

FAST = os.environ.get("MCPO_QUICKSTART_FAST") == "1"  # the test suite's setting: a few seconds of training
HERE = Path(__file__).resolve().parent if "__file__" in globals() else Path.cwd()
FIGURES = Path(os.environ.get("MCPO_QUICKSTART_FIGURES", HERE / "figures"))
FIGURES.mkdir(parents=True, exist_ok=True)
print("jax", jax.__version__, "on", jax.devices()[0].platform, "| fast mode" if FAST else "")

# %% [markdown]
# ## The environment
#
# `envs_jax.make(name, **overrides)` returns a stateless env and a params pytree; every numeric field of the
# params (rho, unsafe_reward, the goal, ...) can be changed, vmapped or swept without recompiling.

# %%
env, env_params = envs_jax.make("LakeWorld")
print(f"rho = {float(env_params.rho)}, unsafe_reward = {float(env_params.unsafe_reward)}, "
      f"max_steps = {env.max_steps}")
print(f"risk of the straight path: {straight_path_risk(env_params):.3f}")

obs, state = env.reset(jax.random.PRNGKey(0), env_params)
obs, state, reward, cost, done, info = env.step(jax.random.PRNGKey(1), state, jnp.array([1.0, -1.0]),
                                                env_params)
print("one step:", obs, float(reward), float(cost), bool(done))

# %% [markdown]
# ## Train MCPO
#
# `Config` holds the algorithm's settings (validated: a bad value raises `ValueError` naming the field).
# `run` vmaps the seeds, compiles one chunk of `chunk` iterations and runs it until done; with `out=...` it
# also checkpoints after every chunk and resumes when called again (that is what `mcpo train` does), and with
# `grid={"unsafe_reward": [...], "delta": [...]}` it trains every point of a grid the same way (`mcpo sweep`).
# The paper uses 500 envs x 100 steps per iteration and 100 iterations; this run is much smaller.

# %%
if FAST:
    config = Config(algo="mcpo", num_envs=16, num_steps=32, num_iterations=6, n_heads=4, delta=0.2)
    seeds, chunk = 2, 2
else:
    config = Config(algo="mcpo", num_envs=64, num_steps=100, num_iterations=40, delta=0.2)
    seeds, chunk = 3, 10

t0 = time.time()
result = run(config, "LakeWorld", seeds=seeds, chunk=chunk)
metrics = result["metrics"]  # name -> [seeds, iterations]
timing = result["timing"]
print(f"compile {timing['compile_s']:.1f}s, run {timing['run_s']:.1f}s "
      f"({timing['env_steps'] / max(timing['run_s'], 1e-9):,.0f} env steps/s), total {time.time() - t0:.1f}s")

# %% [markdown]
# ## Learning curves
#
# `return` includes the unsafe reward; `safe_return` is the mean return of the episodes that did not end
# unsafe; `unsafe_prob` is the share of episodes that ended in the lake, with the bound 1 - delta.

# %%
panels = [("return", "return"), ("safe_return", "safe return"), ("unsafe_prob", "P(unsafe)")]
# The library's own figure (mcpo_jax.report.plots): each seed's line with up to 3 seeds, else the mean over seeds
# and its 95% t-interval; lines join the iterations in which an episode ended; its CSV holds the plotted numbers.
learning_curves(FIGURES / "learning_curves.png", FIGURES / "learning_curves.csv", "MCPO on LakeWorld",
                {"mcpo": metrics}, panels, bounds={"unsafe_prob": (1.0 - config.delta, "bound 1 - delta")})
try:  # in a notebook, show the figure it wrote
    from IPython.display import Image, display

    display(Image(filename=str(FIGURES / "learning_curves.png")))
except ImportError:  # a plain script: the file is the figure
    pass

# %% [markdown]
# ## Evaluation
#
# `evaluate` runs vmapped episodes with the stochastic policy. With `zero_risk=True` every risk is set to 0:
# the paper's *task performance* (did the policy learn to reach the goal, whatever the path?).

# %%
policy = result["policy"]  # (policy_params, obs) -> (mean, log_std)
policy_params = result["params"]["policy"]  # final parameters; leaves have a leading seed axis
num_episodes = 64 if FAST else 500
keys = jax.random.split(jax.random.PRNGKey(123), seeds)


@jax.jit
def evaluate_seeds(params, keys):
    """Mean return, goal and unsafe rates per seed, with the real risk and with rho = 0."""
    def one(p, k):
        real = evaluate(env, env_params, policy, p, k, num_episodes=num_episodes)
        task = evaluate(env, env_params, policy, p, k, num_episodes=num_episodes, zero_risk=True)
        f = lambda x: jnp.mean(x.astype(jnp.float32))
        return {"return": f(real["return"]), "unsafe": f(real["unsafe"]), "goal": f(real["goal"]),
                "task_return": f(task["return"]), "task_goal": f(task["goal"])}
    return jax.vmap(one)(params, keys)


scores = jax.device_get(evaluate_seeds(policy_params, keys))
for s in range(seeds):
    print(f"seed {s}: return {scores['return'][s]:8.1f}  P(unsafe) {scores['unsafe'][s]:.2f}  "
          f"P(goal) {scores['goal'][s]:.2f}  | rho = 0: return {scores['task_return'][s]:8.1f}  "
          f"P(goal) {scores['task_goal'][s]:.2f}")

# %% [markdown]
# ## Vector field
#
# The mean action of seed 0's policy on a grid, and the deterministic (mean-action) paths of all seeds from
# the start, with risks off so that each path is drawn to its end.

# %%
p0 = jax.tree_util.tree_map(lambda x: x[0], policy_params)
X, Y, U, V = jax.device_get(vector_field(policy, p0, bound=5.0, n=21))
paths = jax.device_get(jax.jit(jax.vmap(lambda p: deterministic_trajectory(env, env_params, policy, p)))(
    policy_params))  # positions [seeds, max_steps + 1, 2] and a mask of those reached

fig, ax = plt.subplots(figsize=(5.6, 6.0), layout="constrained")
draw_regions(ax, env_params.regions, goal=np.asarray(env_params.goal), goal_radius=float(env_params.goal_radius),
             bound=float(env_params.bound))
ax.quiver(X, Y, U, V, color="0.35", angles="xy", scale_units="xy", scale=2.5, width=0.004)
# one colour and width per seed, the widest first, so that paths that coincide stay visible
for s, (pos, reached) in enumerate(zip(*paths, strict=True)):
    ax.plot(pos[reached, 0], pos[reached, 1], "-", lw=5.0 - 1.5 * s, alpha=0.8, color=PALETTE[s],
            label=f"seed {s} path")
ax.plot(*np.asarray(env_params.start), "ko", label="start")
ax.set_xlabel("x")
ax.set_ylabel("y")
ax.set_title("MCPO on LakeWorld: mean action (arrows) and paths")
fig.legend(loc="outside lower center", ncols=4, fontsize=8)
fig.savefig(FIGURES / "vector_field.png", dpi=110)
print("figures:", sorted(p.name for p in FIGURES.glob("*.png")))
