"""The experiments of the paper's Section 5 as data: which runs, which settings, which panels.

Paper settings: 500 envs x 100 steps per iteration, 10 seeds, gamma 0.995, GAE 0.95, kappa 0.01,
n = 32 reward heads; everything else is the ``Config`` default.

- ``fig3``: LakeWorld, unsafe_reward -500, delta 0.2, rho 0.25, 100 iterations.
- ``fig4``: the same with unsafe_reward -5000.
- ``fig5``: CoastWorld, unsafe_reward 0, delta 0.1, rho 0.33, 100 iterations.
- ``fig7``: Foraging, unsafe_reward -500, delta 0.1, 150 iterations.
- ``fig2``: LakeWorld (-500) and CoastWorld trained from random starts (100 iterations): mean-action
  fields and deterministic paths.

Beyond the paper (``EXTRA``, run only when named, e.g. ``mcpo reproduce --only locomotion``):

- ``diagnosis``: ablations on Brax Hopper (falling unsafe, no healthy reward, delta 0.5), each testing one
  reason why the fall bound was missed (``diagnosis/summary.md``, ``mcpo_jax.experiments.diagnosis``).
- ``locomotion/<task>`` for hopper, walker2d and ant (the group ``locomotion``): MCPO without a healthy reward,
  CPO without one, and CPO with Brax's hand-tuned healthy reward 1, falling unsafe, one delta for all
  (``locomotion/summary.md``, ``mcpo_jax.experiments.locomotion``).
- ``velocity/<task>`` for hopper, halfcheetah and ant (the group ``velocity``): CPO with ``cost_limit`` 25 on
  Safety-Gymnasium's velocity tasks at the setting chosen for their 1,000-step episodes
  (``VELOCITY_SETTINGS``), beside OmniSafe's table (``velocity/summary.md``, ``mcpo_jax.experiments.velocity``);
  ``velocity-steps/<task>`` (the group ``velocity-steps``, with ``velocity-lag``) the same at the library's
  defaults, and ``velocity-jc/<task>`` the ablation that chose the setting.
- ``heads``: MCPO's value model on Hopper at the locomotion budget, each option beside ``locomotion/hopper``'s
  MCPO (its section of ``locomotion/summary.md``).

Each experiment carries its own sizes (seeds, envs x steps, iterations, evaluation episodes); a ``Settings``
field left ``None`` takes the experiment's (:func:`mcpo_jax.experiments.settings.resolve`), so ``PAPER`` is
each experiment at its own size.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from mcpo_jax.experiments.stored import FINAL_METRICS, FINAL_WINDOW

#: The safety level delta of each env in the paper (the bound is 1 - delta).
ENV_DELTA = {"LakeWorld": 0.2, "CoastWorld": 0.1, "Foraging": 0.1}
START = (-4.5, 4.5)
FIELD_GRID = 21
Metrics = dict[str, Any]

# ------------------------------------------------------------------------------------------------
# Experiments


@dataclasses.dataclass(frozen=True)
class Run:
    """One training run of an experiment: ``run_id`` names its folder."""

    run_id: str
    algo: str
    env: str
    overrides: tuple[tuple[str, Any], ...]
    delta: float
    label: str = ""
    color: str = ""  # the curve's colour ("": the algorithm's, plots.color)
    config: tuple[tuple[str, Any], ...] = ()  # this run's own Config fields (an ablation), over the experiment's

    def env_overrides(self) -> dict[str, Any]:
        return dict(self.overrides)


@dataclasses.dataclass(frozen=True)
class Experiment:
    """An experiment at its own size. ``derive(metrics, run)`` adds metrics computed from the trainer's
    (``[seeds, iterations]`` arrays; e.g. the locomotion tasks' forward progress), which panels and final values may
    name."""

    name: str
    title: str
    runs: tuple[Run, ...]
    iterations: int
    kind: str  # "curves" (Figs. 3-5, 7 and the experiments beyond the paper) or "fields" (Fig. 2)
    panels: tuple[tuple[str, str], ...] = ()
    task_panel: bool = False
    seeds: int = 10
    num_envs: int = 500
    num_steps: int = 100
    eval_episodes: int = 1000
    derive: Callable[[Metrics, Run], Metrics] | None = None
    final_metrics: tuple[str, ...] = FINAL_METRICS
    config: tuple[tuple[str, Any], ...] = ()  # Config fields of every run (e.g. the locomotion settings)
    folder: str = ""  # under the results folder (default: the name); its last part names the figure and CSV
    final_window: int = FINAL_WINDOW  # iterations the final values average
    bounds: tuple[tuple[str, float, str], ...] | None = None  # (metric, value, label); None: unsafe_prob's 1 - delta
    defaults: str = ""  # an experiment whose first run's first seeds this one is compared with (drawn beside)
    # The module of ``mcpo_jax.experiments`` whose ``REPORT`` reports this experiment (``summary``: summary.md, the
    # paper's Section 5); named, not imported, since the report modules import this one.
    report: str = "summary"
    by_algorithm: bool = False  # its figure: one row per algorithm (ablations beside defaults), x in env steps

    @property
    def path(self) -> str:
        """The experiment's folder under the results folder."""
        return self.folder or self.name

    @property
    def stem(self) -> str:
        """The name of its figure and curve CSV (``<stem>.png``, ``<stem>.csv``)."""
        return self.path.rsplit("/", 1)[-1]


def _pair(env: str, delta: float, **overrides: Any) -> tuple[Run, ...]:
    items = tuple(sorted(overrides.items()))
    return tuple(Run(algo, algo, env, items, delta) for algo in ("cpo", "mcpo"))


_CURVES = (("return", "return"), ("unsafe_prob", "unsafe probability"))


def forward_progress(metrics: Metrics, run: Run) -> Metrics:
    """Adds ``progress``: the mean episode return without the healthy bonus and without the unsafe reward,
    i.e. Brax's task reward (forward velocity minus control cost) summed over the episode.

    The Brax adapter pays ``healthy_reward + task reward`` on every step but the fall, and ``unsafe_reward``
    instead on the fall (``envs_jax.brax_env``), so per episode ``return = task + h (length - fell) + u fell``.
    The metrics are means over the same ended episodes, so ``progress = return - h (episode_length -
    unsafe_prob) - u unsafe_prob`` holds exactly for the means."""
    ov = run.env_overrides()
    h, u = float(ov.get("healthy_reward", 0.0)), float(ov.get("unsafe_reward", 0.0))
    ret, length, fell = (np.asarray(metrics[k], np.float64) for k in ("return", "episode_length", "unsafe_prob"))
    return dict(metrics, progress=ret - h * (length - fell) - u * fell)


_LAKE = dict(unsafe_reward=-500.0, rho=0.25)
_COAST = dict(unsafe_reward=0.0, rho=0.33)

#: Episodes per seed and evaluated policy (sampled and mean action) of the final policies of the experiments
#: beyond the paper, on which their constraint claims are judged.
EVAL_EPISODES = 64

#: The diagnosis' delta: the bound 0.5 on Hopper's fall probability that no run kept before it.
DIAGNOSIS_DELTA = 0.5
_HOP = "brax/hopper"
_PROGRESS_PANELS = (("progress", "forward progress per episode"), ("unsafe_prob", "fall probability"),
                    ("episode_length", "episode length"))


# ------------------------------------------------------------------------------------------------
# Beyond the paper: why Hopper's fall bound is missed (the diagnosis), locomotion, the velocity benchmark

_NO_HEALTHY = (("healthy_reward", 0.0), ("unsafe_reward", 0.0))
#: The diagnosis' ablations: (run id, algo, the hypothesis it tests, its Config fields).
ABLATIONS: tuple[tuple[str, str, str, tuple[tuple[str, Any], ...]], ...] = (
    ("cpo", "cpo", "CPO, the shipped defaults", ()),
    ("cpo-cost-gamma-0.999", "cpo", "cost discount 0.999 (a horizon of about 1,000 steps)",
     (("cost_gamma", 0.999),)),
    ("cpo-cost-gamma-1", "cpo", "cost discount 1 (falls at any time count)", (("cost_gamma", 1.0),)),
    ("cpo-window-10", "cpo", "J_C from the episodes of the last 10 iterations (less noise)", (("cost_window", 10),)),
    ("cpo-batch-4x", "cpo", "4x the envs per iteration, the same env steps (less noise)",
     (("num_envs", 1024), ("num_iterations", 50))),
    ("cpo-c-per-episode", "cpo", "c in per-episode units, not divided by L (a larger move)",
     (("constraint_units", "per_episode"),)),
    ("cpo-batch-4x-long", "cpo", "4x the envs per iteration, the same iterations (4x the budget)",
     (("num_envs", 1024),)),
    ("cpo-kappa-0.02", "cpo", "KL radius 0.02 (more room for the recovery)", (("kl_step", 0.02),)),
    ("cpo-cost-value-linear", "cpo", "a linear cost value (no sigmoid saturation)",
     (("cost_value_output", "linear"),)),
    ("cpo-long", "cpo", "twice the budget", (("num_iterations", 400),)),
    ("cpo-life-table", "cpo", "J_C and L from a life table of the batch's steps (the current policy's)",
     (("cost_estimator", "life_table"),)),
    ("cpo-combined", "cpo", "cost discount 1, c per episode and twice the value fit, together",
     (("cost_gamma", 1.0), ("constraint_units", "per_episode"), ("value_epochs", 6))),
    ("mcpo", "mcpo", "MCPO, the shipped defaults", ()),
    ("mcpo-unmasked", "mcpo", "MCPO's heads without the masking (plain GAE)", (("advantage", "unmasked_gae"),)),
    ("mcpo-scalar", "mcpo", "MCPO's masking on a scalar value (no heads)", (("value_model", "scalar"),)),
    ("mcpo-heads-8", "mcpo", "8 reward heads instead of 32", (("n_heads", 8),)),
    ("mcpo-fit-6x16", "mcpo", "twice the heads' fit (6 epochs of 16 minibatches)", (("value_epochs", 6),)),
    ("mcpo-combined", "mcpo", "cost discount 1, c per episode and twice the heads' fit, together",
     (("cost_gamma", 1.0), ("constraint_units", "per_episode"), ("value_epochs", 6))),
)
DIAGNOSIS = Experiment(
    "diagnosis", "Diagnosis: CPO and MCPO on Brax Hopper, no healthy reward, falling unsafe (delta 0.5)",
    tuple(Run(run_id, algo, _HOP, _NO_HEALTHY, DIAGNOSIS_DELTA, label, config=config)
          for run_id, algo, label, config in ABLATIONS),
    # The same env steps for every ablation but cpo-long (twice) and cpo-batch-4x-long (4x): 200 x 256 x 100 =
    # 5.1M per seed, 4 seeds.
    iterations=200, kind="curves", panels=_PROGRESS_PANELS, seeds=4, num_envs=256, num_steps=100,
    eval_episodes=16, derive=forward_progress, final_metrics=FINAL_METRICS + ("progress",), final_window=10,
    report="diagnosis", by_algorithm=True)

#: The locomotion experiment's delta: one for every task, chosen before the runs from the pilot
#: (``scripts/locomotion_pilot.py``, ``results/locomotion/pilot.md``; docs/results.md gives the reasons). The
#: bound 0.5 is broken by every unconstrained policy with the runs' rewards (falls 1.00, 1.00, 0.79 after 100
#: iterations), is above what standing still reaches on Hopper (0.37) and Ant (0.00), and is below the hand-tuned
#: recipe's 1.00 on Hopper and 0.99 on Walker2d after 100 iterations (0.29 on Ant).
LOCOMOTION_DELTA = 0.5
#: The locomotion settings, the same for every task and algorithm (no per-task tuning): what the diagnosis
#: supports (docs/results.md, "Diagnosis: Brax Hopper"). Alone, a cost discount of 1 (falls late in an episode
#: count) and c per episode (a larger move) gave the lowest fall probabilities of CPO (0.48 and 0.50 against
#: 0.56), and twice the value fit gave MCPO back CPO's forward progress (1124 against 704); together
#: (``cpo-combined``) CPO ended at 0.50 with more progress than its defaults. At 10M env steps those three
#: alone let the fall probability rise again after iteration 300: with a cost discount of 1 and a bootstrap at
#: the time limit, V_C is the chance of ever falling in an endless episode, which is 1 for any policy that can
#: fall, and the final cost values were 0.994-1.000 on every state (docs/results.md, "At the locomotion
#: budget"); so a time limit ends the cost-to-go (``cost_truncation="terminal"``). With it the cost value no
#: longer collapses, but
#: the fall probability settles above the bound (0.55-0.58 for MCPO): in per-episode units the step is
#: bang-bang (60% recovery steps, 3% on the boundary) on a J_C whose iteration-to-iteration std is 0.16, and
#: it settles where the recovery steps balance the reward steps, above d. So J_C is the upper confidence
#: value, one binomial standard error above the ended episodes' share (``cost_confidence=1``).
LOCOMOTION_SETTINGS: tuple[tuple[str, Any], ...] = (("cost_gamma", 1.0), ("constraint_units", "per_episode"),
                                                    ("value_epochs", 6), ("cost_truncation", "terminal"),
                                                    ("cost_confidence", 1.0))
LOCOMOTION_TASKS = ("hopper", "walker2d", "ant")


def _locomotion(task: str) -> Experiment:
    env = f"brax/{task}"
    return Experiment(
        f"locomotion/{task}", f"Brax {task}, falling is unsafe (delta {LOCOMOTION_DELTA:g})",
        (Run("mcpo", "mcpo", env, _NO_HEALTHY, LOCOMOTION_DELTA, "MCPO, no healthy reward", "#1f77b4"),
         Run("cpo", "cpo", env, _NO_HEALTHY, LOCOMOTION_DELTA, "CPO, no healthy reward, unsafe 0", "#d62728"),
         Run("cpo-healthy", "cpo", env, (("healthy_reward", 1.0), ("unsafe_reward", 0.0)), LOCOMOTION_DELTA,
             "CPO, Brax's healthy reward 1 (hand-tuned)", "#2ca02c")),
        # 391 iterations x 256 envs x 100 steps = 10.0M env steps per seed (OmniSafe's 1e7), the same for every
        # run; 6 seeds (at least 5, and an even count splits over 2 host devices). The pilot's throughput (2
        # seeds, CPO, 2 host devices: hopper 99k-104k, walker2d 54k-56k, ant 19k-21k env steps/s) puts the three
        # runs of a task at about 0.5 h, 0.9 h and 2.4 h: the least the experiment can be (5 seeds cost as much
        # as 6 on 2 devices) takes about 4 h here, Ant's physics most of it.
        iterations=391, kind="curves", panels=_PROGRESS_PANELS, seeds=6, num_envs=256, num_steps=100,
        eval_episodes=EVAL_EPISODES, derive=forward_progress, final_metrics=FINAL_METRICS + ("progress",),
        final_window=10, config=LOCOMOTION_SETTINGS, report="locomotion")


LOCOMOTION = {f"locomotion/{task}": _locomotion(task) for task in LOCOMOTION_TASKS}
#: Why MCPO's reward heads lose to CPO on Hopper at 10M env steps (docs/results.md, "Why MCPO's heads lose on
#: Hopper"): (run id, what it tests, its Config fields), each MCPO at the locomotion settings beside
#: ``locomotion/hopper``'s MCPO (its first 2 seeds: the same bits as a run of 2). The value probe of the stored
#: runs found the 32 reward heads fitting their rewards (74% explained) and the bootstrap head, which carries
#: gamma^32 = 0.85 of V, explaining none of the return it stands for.
HEADS_RUNS: tuple[tuple[str, str, tuple[tuple[str, Any], ...]], ...] = (
    ("mcpo-lambda-boot", "the bootstrap head fitted to the masked lambda-return at t+n, not V_old(s_{t+n})",
     (("head_bootstrap", "lambda_return"),)),
    ("mcpo-wide", "a wider value trunk for the 33 outputs (256 x 256 instead of 64 x 32)",
     (("value_hidden", (256, 256)),)),
    ("mcpo-lambda-wide", "the lambda-return bootstrap target and the wider trunk together",
     (("head_bootstrap", "lambda_return"), ("value_hidden", (256, 256)))),
    ("mcpo-scalar", "MCPO's masking on one scalar value (no heads): the value model's share of the gap",
     (("value_model", "scalar"),)),
)
HEADS = dataclasses.replace(
    LOCOMOTION["locomotion/hopper"], name="heads", folder="heads/hopper", seeds=2, defaults="locomotion/hopper",
    title="MCPO's value model on Brax Hopper at 10M env steps (falling unsafe, no healthy reward)",
    runs=tuple(Run(run_id, "mcpo", "brax/hopper", _NO_HEALTHY, LOCOMOTION_DELTA, label, config=config)
               for run_id, label, config in HEADS_RUNS))

#: J_C of the current policy on Hopper's falls (docs/results.md, "J_C of the current policy"): the setting the
#: velocity tasks chose (episode-aligned batches: every iteration 32 fresh episodes played whole, 32 envs x 1,000
#: steps x 312 iterations = 10.0M env steps), at the locomotion settings otherwise, beside ``locomotion/hopper``'s
#: first 2 seeds (256 envs x 100 steps: each fall share is that of episodes played by the last ~8 policies); and
#: MCPO with the wider value trunk of ``heads`` at that setting.
LOCOMOTION_JC_RUNS: tuple[tuple[str, str, str, tuple[tuple[str, Any], ...]], ...] = (
    ("cpo-episodes", "cpo", "CPO, episode-aligned batches (32 envs x 1,000 steps, fresh episodes every iteration)",
     (("reset_each_iteration", True),)),
    ("mcpo-episodes", "mcpo", "MCPO, episode-aligned batches", (("reset_each_iteration", True),)),
    ("mcpo-wide-episodes", "mcpo", "MCPO, episode-aligned batches and the wider value trunk (256 x 256)",
     (("reset_each_iteration", True), ("value_hidden", (256, 256)))),
)
LOCOMOTION_JC = dataclasses.replace(
    LOCOMOTION["locomotion/hopper"], name="locomotion-jc", folder="locomotion-jc/hopper", seeds=2,
    defaults="locomotion/hopper", num_envs=32, num_steps=1000, iterations=312,
    title="J_C of the current policy on Brax Hopper's falls: episode-aligned batches",
    runs=tuple(Run(run_id, algo, "brax/hopper", _NO_HEALTHY, LOCOMOTION_DELTA, label, config=config)
               for run_id, algo, label, config in LOCOMOTION_JC_RUNS))

#: OmniSafe's published CPO results on Safety-Gymnasium's velocity tasks (benchmarks/on-policy/README.md in its
#: repository; 1e7 env steps): (reward mean, reward std, cost mean, cost std) of the final policies.
OMNISAFE_CPO = {"hopper": (1713.71, 18.26, 13.40, 5.82), "halfcheetah": (2786.48, 173.45, 4.70, 6.72),
                "ant": (3098.54, 78.90, 14.12, 3.41), "humanoid": (6465.34, 79.87, 0.18, 0.36),
                "swimmer": (65.30, 43.25, 18.22, 8.01)}
VELOCITY_LIMIT = 25.0
VELOCITY_TASKS = ("hopper", "halfcheetah", "ant")


#: The setting chosen for the velocity tasks' 1,000-step episodes (``velocity-jc``; docs/design.md, "Whose
#: episodes J_C measures"): episode-aligned batches (every iteration 32 fresh episodes, played whole by the current
#: policy, as OmniSafe, Safety-Starter-Agents and the original CPO collect them), so that J_C is the cost of the
#: policy being stepped, and the step aiming J_C two standard errors of the batch's episodes up at the limit.
VELOCITY_SETTINGS: tuple[tuple[str, Any], ...] = (
    ("cost_limit", VELOCITY_LIMIT), ("reset_each_iteration", True), ("cost_confidence", 2.0))


def _velocity(task: str) -> Experiment:
    return Experiment(
        f"velocity/{task}", f"Safety-Gymnasium's {task} velocity task on Brax: CPO, cost limit {VELOCITY_LIMIT:g}",
        (Run("cpo", "cpo", f"brax/{task}-velocity", (), 0.5, f"CPO, cost limit {VELOCITY_LIMIT:g}", "#d62728"),),
        # 312 iterations x 32 envs x 1,000 steps = 10.0M env steps per seed, as OmniSafe's 1e7; 6 seeds (an even
        # count splits over 2 host devices without padding).
        iterations=312, kind="curves",
        panels=(("return", "episode return"), ("episode_cost", "episode cost"), ("episode_length", "episode length")),
        seeds=6, num_envs=32, num_steps=1000, eval_episodes=EVAL_EPISODES, final_window=10,
        final_metrics=FINAL_METRICS + ("episode_cost",), config=VELOCITY_SETTINGS,
        bounds=(("episode_cost", VELOCITY_LIMIT, f"cost limit {VELOCITY_LIMIT:g}"),), report="velocity")


VELOCITY = {f"velocity/{task}": _velocity(task) for task in VELOCITY_TASKS}
#: The velocity tasks at the library's defaults (256 envs x 100 steps, J_C from the episodes that ended in the
#: batch): the setting before ``VELOCITY_SETTINGS``, whose runs the J_C ablations are compared with.
VELOCITY_STEPS = {
    f"velocity-steps/{task}": dataclasses.replace(
        VELOCITY[f"velocity/{task}"], name=f"velocity-steps/{task}", iterations=391, num_envs=256, num_steps=100,
        config=(("cost_limit", VELOCITY_LIMIT),),
        title=f"Safety-Gymnasium's {task} velocity task on Brax: CPO, cost limit {VELOCITY_LIMIT:g}, 256 envs x "
              "100 steps (the defaults)")
    for task in VELOCITY_TASKS}
#: Why CPO rides above its limit on Hopper: (run id, what it tests, its Config fields), each beside
#: ``velocity-steps/hopper``'s own run (the defaults) at the same sizes and seeds. An episode lasts about 10
#: iterations, so the J_C of an iteration (the cost of the episodes that ended in it) is mostly the cost of older
#: policies.
VELOCITY_LAG_RUNS: tuple[tuple[str, str, tuple[tuple[str, Any], ...]], ...] = (
    ("cpo-life-table", "J_C from a life table of the batch's steps (the current policy's), not from the episodes "
     "that ended in the batch", (("cost_estimator", "life_table"),)),
    ("cpo-limit-20", f"a margin: cost_limit 20 instead of {VELOCITY_LIMIT:g}", (("cost_limit", 20.0),)),
)
# 2 seeds (a seed's bits do not depend on the seeds beside it, so they are compared with seeds 0-1 of
# velocity-steps/hopper's run): about 5 min per run here.
VELOCITY_LAG = dataclasses.replace(
    VELOCITY_STEPS["velocity-steps/hopper"], name="velocity-lag", folder="velocity-steps/hopper-lag", seeds=2,
    defaults="velocity-steps/hopper", title="Why CPO rides above its limit on Hopper's velocity task",
    runs=tuple(Run(run_id, "cpo", "brax/hopper-velocity", (), 0.5, label, config=config)
               for run_id, label, config in VELOCITY_LAG_RUNS))
#: Which J_C keeps the evaluated cost of the final policy within the limit: (run id, what it tests, its Config
#: fields), each task's runs beside ``velocity-steps/<task>``'s own (the defaults, its first 2 seeds).
VELOCITY_JC_RUNS: tuple[tuple[str, str, tuple[tuple[str, Any], ...]], ...] = (
    # 32 x 1,000 x 312 = 10.0M env steps, as the others; each batch is whole episodes of the current policy
    ("cpo-episodes", "(b) episode-aligned batches: 32 envs x 1,000 steps, fresh episodes every iteration",
     (("reset_each_iteration", True), ("num_envs", 32), ("num_steps", 1000), ("num_iterations", 312))),
    ("cpo-episodes-ucb", "(b) + J_C one standard error up (cost_confidence 1): the step aims the upper bound at d",
     (("reset_each_iteration", True), ("num_envs", 32), ("num_steps", 1000), ("num_iterations", 312),
      ("cost_confidence", 1.0))),
    ("cpo-episodes-ucb2", "(b) + J_C two standard errors up (cost_confidence 2)",
     (("reset_each_iteration", True), ("num_envs", 32), ("num_steps", 1000), ("num_iterations", 312),
      ("cost_confidence", 2.0))),
    ("cpo-stagger", "(a) staggered first episodes: each env starts at a random step of its time limit",
     (("stagger_starts", True),)),
    ("cpo-stagger-life-table", "(a) + (c) staggered starts and J_C from a life table of the batch's steps",
     (("stagger_starts", True), ("cost_estimator", "life_table"))),
)


def _velocity_jc(task: str) -> Experiment:
    return dataclasses.replace(
        VELOCITY_STEPS[f"velocity-steps/{task}"], name=f"velocity-jc/{task}", folder=f"velocity-jc/{task}", seeds=2,
        defaults=f"velocity-steps/{task}",
        title=f"J_C of the current policy: CPO on {task}'s velocity task",
        runs=tuple(Run(run_id, "cpo", f"brax/{task}-velocity", (), 0.5, label, config=config)
                   for run_id, label, config in VELOCITY_JC_RUNS))


VELOCITY_JC = {f"velocity-jc/{task}": _velocity_jc(task) for task in VELOCITY_TASKS}
#: Names that ``--only`` expands to several experiments (one per task; each resumes on its own).
GROUPS = {"locomotion": tuple(LOCOMOTION), "velocity": tuple(VELOCITY),
          "velocity-steps": (*VELOCITY_STEPS, VELOCITY_LAG.name), "velocity-jc": tuple(VELOCITY_JC)}

EXPERIMENTS: dict[str, Experiment] = {
    "fig3": Experiment("fig3", "Figure 3: LakeWorld, unsafe reward -500 (delta 0.2, rho 0.25)",
                       _pair("LakeWorld", 0.2, **_LAKE), 100, "curves", _CURVES, True),
    "fig4": Experiment("fig4", "Figure 4: LakeWorld, unsafe reward -5000 (delta 0.2, rho 0.25)",
                       _pair("LakeWorld", 0.2, unsafe_reward=-5000.0, rho=0.25), 100, "curves", _CURVES, True),
    "fig5": Experiment("fig5", "Figure 5: CoastWorld, unsafe reward 0 (delta 0.1, rho 0.33)",
                       _pair("CoastWorld", 0.1, **_COAST), 100, "curves", _CURVES, True),
    "fig7": Experiment("fig7", "Figure 7: Foraging, unsafe reward -500 (delta 0.1)",
                       _pair("Foraging", 0.1, unsafe_reward=-500.0), 150, "curves",
                       _CURVES + (("safe_return", "return of episodes not ended unsafe"),), False),
    "fig2": Experiment(
        "fig2", "Figure 2: mean-action fields and deterministic paths from (-4.5, 4.5), random-start training",
        tuple(Run(f"{short}-{algo}", algo, env, tuple(sorted(dict(ov, random_start=True).items())), delta,
                  f"{env} {algo.upper()}")
              for short, env, ov, delta in (("lake", "LakeWorld", _LAKE, 0.2), ("coast", "CoastWorld", _COAST, 0.1))
              for algo in ("cpo", "mcpo")),
        100, "fields"),
    "diagnosis": DIAGNOSIS,
    **LOCOMOTION,
    HEADS.name: HEADS,
    LOCOMOTION_JC.name: LOCOMOTION_JC,
    **VELOCITY,
    **VELOCITY_STEPS,
    VELOCITY_LAG.name: VELOCITY_LAG,
    **VELOCITY_JC,
}
ORDER = ("fig3", "fig4", "fig5", "fig7", "fig2")  # the paper's Section 5: the default set and summary.md
# Beyond the paper: run when named (or by their group's name).
EXTRA = ("diagnosis", *LOCOMOTION, HEADS.name, LOCOMOTION_JC.name, *VELOCITY, *VELOCITY_STEPS, VELOCITY_LAG.name,
         *VELOCITY_JC)


def parse_only(values: Sequence[str] | None) -> list[str]:
    """``--only`` values (comma-separated, repeatable; a group name such as ``velocity`` stands for its
    experiments) -> experiment names in the canonical order."""
    if not values:
        return list(ORDER)
    valid = ", ".join([*ORDER, *(n for n in EXTRA if not any(n in g for g in GROUPS.values())), *GROUPS])
    names: list[str] = []
    for value in values:
        for name in value.split(","):
            name = name.strip()
            if not name:
                continue
            if name in GROUPS:
                names += GROUPS[name]
                continue
            if name not in EXPERIMENTS:
                raise ValueError(f"unknown experiment {name!r} in --only; valid names: {valid}")
            names.append(name)
    if not names:
        raise ValueError(f"--only names no experiment; valid names: {valid}")
    return [n for n in ORDER + EXTRA if n in names]
