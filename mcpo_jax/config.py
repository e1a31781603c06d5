"""Configuration: static fields (shapes, counts, choices) apart from traceable hyperparameters.

``Config`` is a frozen dataclass validated in ``__post_init__`` so that a bad value raises
``ValueError`` naming the field before anything is compiled. The traceable part is exported as a
``HyperParams`` pytree (``config.hyperparams()``); ``make_train`` closes over the static part only,
so ``train(key, hparams)`` can be vmapped over a hyperparameter exactly like over a seed.

Paper defaults (Section 5): 5e4 steps per iteration (500 envs x 100 steps), 100 iterations,
gamma 0.995, GAE lambda 0.95, kappa (``kl_step``) 0.01, hidden (64, 32) tanh, n = 32 reward heads.
Settings the paper leaves open (value fits, CG, line search) follow the published CPO codes (the CPO
author's rllab code, OpenAI's safety-starter-agents, OmniSafe; docs/design.md): CG 10 iterations, damping
0.1, 10 backtracking steps of 0.8, Adam 1e-3 value fits of 3 epochs of 16 minibatches (48 Adam steps of
3,125 samples per seed; on the Fig. 3 and Fig. 5 settings this learns as 5 epochs of 10 do, for 0.6x the
compute: docs/results.md).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
from flax import struct

ALGOS = ("cpo", "mcpo")
FLOAT32_MAX = 3.4028234663852886e38
ADVANTAGES = ("gae", "masked_mc", "unmasked_gae")
VALUE_MODELS = ("heads", "scalar")
HEAD_BOOTSTRAPS = ("value", "lambda_return")
COST_VALUE_OUTPUTS = ("sigmoid", "linear")
CONSTRAINT_UNITS = ("per_sample", "per_episode")
COST_ESTIMATORS = ("episodes", "life_table")
COST_TRUNCATIONS = ("bootstrap", "terminal")

def traceable(default: Any) -> Any:
    """A ``Config`` field that is a leaf of :class:`HyperParams` (vmap or sweep it like a seed): the one place a
    field is declared traceable; :data:`TRACEABLE`, ``HyperParams`` and the docstring's lists derive from it."""
    return dataclasses.field(default=default, metadata={"traceable": True})


class _ValidatedFields(type):
    """Unknown keyword arguments raise ``ValueError`` with a suggestion, like every other bad field."""

    def __call__(cls, *args: Any, **kwargs: Any) -> Any:
        fields = {f.name for f in dataclasses.fields(cls)}
        for name in kwargs:
            if name not in fields:
                extra = _did_you_mean(name, sorted(fields))
                raise ValueError(f"unknown Config field {name!r}{extra}; fields: {', '.join(sorted(fields))}")
        return super().__call__(*args, **kwargs)


@dataclasses.dataclass(frozen=True)
class Config(metaclass=_ValidatedFields):
    """Everything ``make_train`` needs besides the environment.

    A field declared with :func:`traceable` is a leaf of :class:`HyperParams` (``kl_step`` is kappa of Eq. 7,
    ``delta`` the safety level of Eq. 3: the bound is ``J_C <= 1 - delta``); every other field is static (it
    changes shapes or the compiled structure). The two lists, derived from the declarations, close this
    docstring.

    ``cost_limit``: ``None`` is the paper's constraint, ``P(unsafe) <= 1 - delta`` on unsafe terminations
    (Eq. 3). A number ``d >= 0`` (CPO only) is the CMDP constraint of the published CPO and of OmniSafe:
    the expected undiscounted episode sum of the env's per-step ``cost`` output at most ``d``; the cost value
    model is then linear instead of a sigmoid (docs/design.md, "Per-step costs"). Whether it is set is static;
    its value is traceable. MCPO keeps the paper's constraint: its masking is defined by unsafe terminations.

    ``advantage``: ``"gae"`` is Eq. 13 for CPO and the masked Eq. 14 for MCPO; ``"masked_mc"`` is the
    masked Monte Carlo estimator of Section 4.4.4 (MCPO only); ``"unmasked_gae"`` is MCPO's reward heads with
    plain GAE (Eq. 13), an ablation that charges the unsafe transition the lost future reward.
    ``value_model``: ``None`` is the algorithm's own (CPO one output, MCPO ``n_heads`` reward heads and a
    bootstrap head); ``"scalar"`` gives MCPO one output fitted to its masked lambda-returns (an ablation).
    ``head_bootstrap`` (MCPO's heads): the target of the bootstrap head R_n(s_t), which stands for V(s_{t+n})
    (Eq. 17): ``"value"`` is the paper's, the previous model's value V_old(s_{t+n}); ``"lambda_return"`` is the
    masked lambda-return at t+n, V_old(s_{t+n}) + A(s_{t+n}) from the batch's own (masked) advantages, the same
    quantity with the batch's rewards in it. ``value_hidden``: the reward value model's hidden sizes (``None``:
    ``hidden``, the policy's), e.g. a wider trunk for MCPO's n + 1 outputs.

    The cost side's options (docs/design.md, "The cost side's options"); the defaults are the paper's:
    ``cost_gamma`` (``None``: the cost advantages and cost value use ``gamma``; a number in (0, 1]: their own
    discount, traceable when set), ``cost_window`` (J_C and L from the episodes that ended in the last
    ``cost_window`` iterations, pooled; 1: this batch's), ``cost_estimator`` (``"episodes"``: J_C and L from
    ended episodes, the paper's; ``"life_table"``: from the per-age termination and cost rates of every step of
    this batch, composed over the env's ``max_steps`` in ``life_table_bins`` age bins, so that J_C is the current
    policy's and not that of the policies which started the episodes now ending), ``constraint_units``
    (``"per_sample"``: c = (J_C - d) / L, the surrogate's units; ``"per_episode"``: c = J_C - d) and
    ``cost_value_output`` (``None``: a sigmoid under the paper's constraint, linear under a per-step cost; or
    ``"sigmoid"``/``"linear"``) and ``cost_truncation`` (``"bootstrap"``: at a time limit the cost advantages
    bootstrap from V_C of the final state, as the reward's do; ``"terminal"``: the episode is over and ended
    safe, so its cost-to-go there is 0, and V_C estimates the unsafe-end probability of the episode, not of
    an endless one: with ``cost_gamma=1`` and a bootstrap, V_C tends to 1 for any policy that can fall) and
    ``cost_confidence`` (z >= 0: J_C is the upper confidence value ``mean + z * s.e.`` of the ended episodes'
    costs, so the step aims that bound at d; 0: the mean, the paper's; needs ``cost_window=1`` and
    ``cost_estimator="episodes"``).

    Whose episodes J_C measures (docs/design.md, "J_C of the current policy"): by default every env starts its
    first episode at step 0 and the batch's ended episodes give J_C, so with episodes longer than ``num_steps``
    they were played by the last ``max_steps / num_steps`` policies and, without early ends, all end in the same
    iteration. ``stagger_starts`` starts each env's first episode at a uniform random step of its time limit
    (``env.with_time``; rsl_rl's ``init_at_random_ep_len``), so that about ``num_envs * num_steps / L`` episodes
    end in every iteration (with ``cost_estimator="life_table"``: every age is seen in every batch).
    ``reset_each_iteration`` starts fresh episodes at every iteration (``num_steps`` at least the env's
    ``max_steps``): every ended episode of a batch was played by the current policy alone, the protocol of
    OmniSafe, Safety-Starter-Agents and the original CPO; J_C and L (and the logged episode metrics) are then
    those of each env's first episode (an episode that starts after an early end ends in the batch only if it is
    short too); ``cost_estimator="life_table"`` estimates from every step of the batch instead.

    ``fvp_fraction``: the share of the batch on which the Fisher-vector products are formed (every
    ``round(1 / fvp_fraction)``-th sample, as in the CPO author's code).

    ``eval_block`` is a memory setting: the line search evaluates its candidate policies on the batch
    ``eval_block`` samples at a time (``mcpo_jax.algo.ops.blocked_sum``), so its live activations are
    ``eval_block x hidden`` per candidate instead of ``batch x hidden`` (0 = the whole batch at once: the
    most memory; on a large batch per device, e.g. thousands of envs on a GPU, a block keeps the line search
    within memory). Results differ between block sizes in float rounding only.
    """

    algo: str = "mcpo"
    advantage: str = "gae"
    num_envs: int = 500
    num_steps: int = 100
    num_iterations: int = 100
    hidden: tuple[int, ...] = (64, 32)
    cg_iters: int = 10
    line_search_steps: int = 10
    value_epochs: int = 3
    value_minibatches: int = 16
    n_heads: int = 32
    fvp_fraction: float = 0.2
    eval_block: int = 1000
    gamma: float = traceable(0.995)
    gae_lambda: float = traceable(0.95)
    kl_step: float = traceable(0.01)
    delta: float = traceable(0.2)
    cg_damping: float = traceable(0.1)
    value_lr: float = traceable(1e-3)
    cost_value_lr: float = traceable(1e-3)
    init_log_std: float = traceable(0.0)
    cost_limit: float | None = traceable(None)  # whether it is set is static; its value is traceable
    cost_gamma: float | None = traceable(None)  # likewise
    cost_window: int = 1
    cost_estimator: str = "episodes"
    life_table_bins: int = 20
    constraint_units: str = "per_sample"
    cost_value_output: str | None = None
    cost_truncation: str = "bootstrap"
    cost_confidence: float = 0.0
    value_model: str | None = None
    head_bootstrap: str = "value"
    value_hidden: tuple[int, ...] | None = None
    stagger_starts: bool = False
    reset_each_iteration: bool = False

    def __post_init__(self) -> None:
        _check_choice("algo", self.algo, ALGOS)
        _check_choice("advantage", self.advantage, ADVANTAGES)
        if self.advantage == "masked_mc" and self.algo != "mcpo":
            raise ValueError("advantage='masked_mc' is the masked Monte Carlo estimator of MCPO; "
                             "use it with algo='mcpo' (CPO allows advantage='gae')")
        for name in ("num_envs", "num_steps", "num_iterations", "cg_iters", "line_search_steps",
                     "value_epochs", "value_minibatches", "n_heads"):
            check_int(name, getattr(self, name))
        if (not isinstance(self.hidden, tuple) or len(self.hidden) == 0
                or any(isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in self.hidden)):
            raise ValueError(f"hidden must be a non-empty tuple of integers >= 1, got {self.hidden!r}")
        if self.value_hidden is not None and (
                not isinstance(self.value_hidden, tuple) or len(self.value_hidden) == 0
                or any(isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in self.value_hidden)):
            raise ValueError(f"value_hidden must be None (hidden) or a non-empty tuple of integers >= 1, "
                             f"got {self.value_hidden!r}")
        if self.value_minibatches > self.num_envs * self.num_steps:
            raise ValueError(f"value_minibatches must be <= num_envs * num_steps "
                             f"({self.num_envs * self.num_steps}), got {self.value_minibatches}")
        _check_range("fvp_fraction", self.fvp_fraction, 0.0, 1.0, lo_open=True)
        if isinstance(self.eval_block, bool) or not isinstance(self.eval_block, int) or self.eval_block < 0:
            raise ValueError(f"eval_block must be an integer >= 0 (0 = the whole batch), got {self.eval_block!r}")
        _check_range("gamma", self.gamma, 0.0, 1.0, hi_open=True)
        _check_range("gae_lambda", self.gae_lambda, 0.0, 1.0)
        _check_range("delta", self.delta, 0.0, 1.0, lo_open=True, hi_open=True)
        for name in ("kl_step", "value_lr", "cost_value_lr"):
            _check_range(name, getattr(self, name), 0.0, math.inf, lo_open=True, hi_open=True)
        _check_range("cg_damping", self.cg_damping, 0.0, math.inf, hi_open=True)
        _check_range("init_log_std", self.init_log_std, -math.inf, math.inf, lo_open=True, hi_open=True)
        if self.cost_limit is not None:
            if isinstance(self.cost_limit, bool) or not isinstance(self.cost_limit, (int, float)):
                raise ValueError(f"cost_limit must be None (the paper's constraint) or a finite number >= 0, "
                                 f"got {self.cost_limit!r}")
            _check_range("cost_limit", self.cost_limit, 0.0, math.inf, hi_open=True)
            if self.algo != "cpo":
                raise ValueError("cost_limit (a per-step cost constraint) is for algo='cpo'; MCPO keeps the "
                                 "paper's constraint on unsafe terminations (cost_limit=None, with delta)")
        self._check_constraint_fields()

    def _check_constraint_fields(self) -> None:
        """The cost side's options (docs/design.md, "The cost side's options") and MCPO's ablations."""
        if self.cost_gamma is not None:
            if isinstance(self.cost_gamma, bool) or not isinstance(self.cost_gamma, (int, float)):
                raise ValueError(f"cost_gamma must be None (the cost advantages use gamma) or a number in (0, 1], "
                                 f"got {self.cost_gamma!r}")
            _check_range("cost_gamma", self.cost_gamma, 0.0, 1.0, lo_open=True)
        check_int("cost_window", self.cost_window, 1)
        _check_choice("cost_estimator", self.cost_estimator, COST_ESTIMATORS)
        check_int("life_table_bins", self.life_table_bins, 1)
        if self.cost_estimator == "life_table" and self.cost_window > 1:
            raise ValueError("cost_window > 1 pools ended episodes (cost_estimator='episodes'); "
                             "cost_estimator='life_table' uses every step of this batch: set cost_window=1")
        _check_choice("constraint_units", self.constraint_units, CONSTRAINT_UNITS)
        if self.cost_value_output is not None:
            _check_choice("cost_value_output", self.cost_value_output, COST_VALUE_OUTPUTS)
        _check_choice("cost_truncation", self.cost_truncation, COST_TRUNCATIONS)
        if isinstance(self.cost_confidence, bool) or not isinstance(self.cost_confidence, (int, float)) \
                or not math.isfinite(self.cost_confidence) or self.cost_confidence < 0:
            raise ValueError(f"cost_confidence must be a finite number >= 0 (standard errors added to J_C), "
                             f"got {self.cost_confidence!r}")
        if self.cost_confidence and (self.cost_window > 1 or self.cost_estimator != "episodes"):
            raise ValueError("cost_confidence > 0 is the standard error of this batch's ended episodes: it needs "
                             "cost_window=1 and cost_estimator='episodes'")
        if self.value_model is not None:
            _check_choice("value_model", self.value_model, VALUE_MODELS)
            if self.algo == "cpo" and self.value_model != "scalar":
                raise ValueError("value_model='heads' (n reward heads, Eq. 17) is MCPO's; CPO's value model is "
                                 "scalar (value_model=None or 'scalar')")
        _check_choice("head_bootstrap", self.head_bootstrap, HEAD_BOOTSTRAPS)
        if self.head_bootstrap != "value" and (self.algo != "mcpo" or self.value_model == "scalar"):
            raise ValueError("head_bootstrap is the target of MCPO's bootstrap head: it needs algo='mcpo' with "
                             "its heads (value_model None or 'heads')")
        if self.head_bootstrap == "lambda_return" and self.advantage != "gae":
            # V + A is the masked lambda-return only with masked GAE: with unmasked GAE it holds the unsafe
            # reward, with the Monte Carlo estimator it is a Monte Carlo return
            raise ValueError(f"head_bootstrap='lambda_return' is the masked lambda-return at t+n: it needs "
                             f"advantage='gae' (masked GAE), got advantage={self.advantage!r}")
        for name in ("stagger_starts", "reset_each_iteration"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        if self.stagger_starts and self.reset_each_iteration:
            raise ValueError("stagger_starts staggers the first episodes, and reset_each_iteration restarts every "
                             "episode at each iteration: set one of them")
        if self.advantage == "unmasked_gae" and self.algo != "mcpo":
            raise ValueError("advantage='unmasked_gae' (MCPO's heads with plain GAE, an ablation) is for "
                             "algo='mcpo' (CPO allows advantage='gae')")

    @property
    def per_step_cost(self) -> bool:
        """The constraint is on the episode sum of per-step costs (``cost_limit`` set), not on P(unsafe)."""
        return self.cost_limit is not None

    @property
    def batch_size(self) -> int:
        """Samples per iteration and seed: ``num_envs * num_steps``."""
        return self.num_envs * self.num_steps

    def hyperparams(self) -> HyperParams:
        """The traceable fields as a pytree of float32 scalars."""
        values = {name: getattr(self, name) for name in TRACEABLE}
        values["cost_limit"] = 0.0 if self.cost_limit is None else values["cost_limit"]
        values["cost_gamma"] = 0.0 if self.cost_gamma is None else values["cost_gamma"]
        return HyperParams(**{name: float(v) for name, v in values.items()})

    def replace(self, **changes: Any) -> Config:
        """A validated copy with some fields changed (unknown names raise ``ValueError``: ``dataclasses.replace``
        goes through the constructor, so the metaclass check and ``__post_init__`` both apply)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        if self.value_hidden is not None:
            d["value_hidden"] = list(self.value_hidden)
        return d

    @staticmethod
    def from_dict(d: dict[str, Any]) -> Config:
        d = dict(d)
        for name in ("hidden", "value_hidden"):
            if d.get(name) is not None:
                d[name] = tuple(d[name])
        return Config().replace(**d)


#: Names of the traceable fields (declared with :func:`traceable`), in the order of :class:`HyperParams`.
TRACEABLE: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(Config) if f.metadata.get("traceable"))
#: The static fields: everything else.
STATIC: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(Config) if f.name not in TRACEABLE)
Config.__doc__ += (f"\n    Static: {', '.join(f'``{n}``' for n in STATIC)}.\n\n"
                   f"    Traceable: {', '.join(f'``{n}``' for n in TRACEABLE)}.\n")


@struct.dataclass
class HyperParams:
    """Traceable hyperparameters (a pytree: vmap or sweep any of them without recompiling); its fields are
    :data:`TRACEABLE` (``cost_limit`` 0.0 under the paper's constraint, ``cost_gamma`` 0.0 when the cost
    advantages share gamma)."""

    __annotations__ = {name: "jax.Array | float" for name in TRACEABLE}  # the fields, derived from Config


def _did_you_mean(name: str, choices: Any) -> str:
    # Imported here: importing envs_jax creates arrays, which starts JAX's backends, and the command line imports
    # this module before it sets the host device count.
    from envs_jax.core import did_you_mean

    return did_you_mean(name, choices)


def is_int(value: Any) -> bool:
    """An integer (Python or NumPy), and not a bool."""
    return not isinstance(value, (bool, np.bool_)) and isinstance(value, (int, np.integer))


def check_int(name: str, value: Any, lo: int = 1) -> int:
    """``value`` as an ``int`` if it is an integer ``>= lo``; else ``ValueError`` naming ``name``: the one
    integer check of every count and flag of the package."""
    if not is_int(value) or value < lo:
        raise ValueError(f"{name} must be an integer >= {lo}, got {value!r}")
    return int(value)


def _check_choice(name: str, value: Any, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        extra = _did_you_mean(str(value), allowed)
        raise ValueError(f"{name} must be one of {', '.join(allowed)}; got {value!r}{extra}")


def _check_range(name: str, value: Any, lo: float, hi: float, *, lo_open: bool = False,
                 hi_open: bool = False) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if abs(value) > FLOAT32_MAX:  # traced as float32: it would become inf
        raise ValueError(f"{name} must be a finite float32 (|x| <= {FLOAT32_MAX:.3g}), got {value!r}")
    bad = (value < lo or (lo_open and value == lo) or value > hi or (hi_open and value == hi))
    if bad:
        lb = "(" if lo_open else "["
        rb = ")" if hi_open else "]"
        raise ValueError(f"{name} must be in {lb}{lo}, {hi}{rb}, got {value!r}")
