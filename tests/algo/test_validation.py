"""Input validation that can fail: one bad field at a time, every validated field reached.

Tables below hold, for every field of ``Config`` and every override ``envs_jax.make`` accepts for LakeWorld,
CoastWorld and Foraging, a strategy of valid values and a list of invalid ones. Two tests check that the
tables are complete (a new field without an entry fails them), so no field can lose its validation
unnoticed:

* ``test_one_bad_field_raises_naming_it`` is parametrized over every (field, invalid value) pair of the
  tables, so each is reached by construction (the number of cases is printed in the test ids): the
  ``ValueError`` must name that field. Deleting one field's check (e.g. ``gae_lambda`` or ``cg_damping``)
  lets its bad values through, and the test fails.
* ``test_one_bad_field_among_random_valid_ones`` draws (hypothesis, 60 derandomised examples) random valid
  values for up to five other fields plus exactly one invalid field, and requires the error to name that
  field before any other validated field: an error that blames the wrong field fails.
* ``test_valid_values_are_kept`` draws only valid values and checks what a bug would break: the built
  ``Config``, its ``HyperParams`` and the env params hold exactly the drawn values.

Unknown (misspelt) names are checked too: the error names the unknown name and suggests the nearest field.
"""

from __future__ import annotations

import dataclasses
import math
import re
from typing import Any

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import envs_jax
from envs_jax import foraging, navigation
from envs_jax.geometry import Regions
from mcpo_jax.config import TRACEABLE, Config

BAD_NUMBERS = [math.nan, math.inf, -math.inf, "0.5", None, [0.1, 0.2]]
BAD_COUNTS = [0, -1, 2.5, True, "4", None, math.nan]
FLOAT32_OVERFLOW = [1e39, -1e39]


def _floats(lo: float, hi: float) -> st.SearchStrategy:
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


# Config: field -> (valid values, invalid values). Valid values keep a small batch so Config stays cheap.
CONFIG: dict[str, tuple[st.SearchStrategy, list[Any]]] = {
    "algo": (st.sampled_from(["cpo", "mcpo"]), ["mcp", "trpo", "", None, 1, "CPO"]),
    "advantage": (st.just("gae"), ["gea", None, 0, "masked"]),
    "num_envs": (st.integers(1, 64), BAD_COUNTS),
    "num_steps": (st.integers(16, 64), BAD_COUNTS),
    "num_iterations": (st.integers(1, 1000), BAD_COUNTS),
    "hidden": (st.lists(st.integers(1, 128), min_size=1, max_size=3).map(tuple),
               [(), (0,), [64, 32], (64, -1), "64", (True,), (8.0,)]),
    "cg_iters": (st.integers(1, 20), BAD_COUNTS),
    "line_search_steps": (st.integers(1, 20), BAD_COUNTS),
    "value_epochs": (st.integers(1, 10), BAD_COUNTS),
    "value_minibatches": (st.integers(1, 16), [*BAD_COUNTS, 10**6]),  # 10**6 > num_envs * num_steps
    "n_heads": (st.integers(1, 64), BAD_COUNTS),
    "fvp_fraction": (_floats(0.01, 1.0), [0.0, -0.5, 1.5, *BAD_NUMBERS]),
    "eval_block": (st.integers(0, 5000), [-1, 2.5, True, "10", None]),
    "gamma": (_floats(0.0, 0.999), [1.0, -0.1, 1.5, *BAD_NUMBERS]),
    "gae_lambda": (_floats(0.0, 1.0), [1.01, -0.1, *BAD_NUMBERS]),
    "kl_step": (_floats(1e-4, 1.0), [0.0, -0.01, *FLOAT32_OVERFLOW, *BAD_NUMBERS]),
    "delta": (_floats(0.01, 0.99), [0.0, 1.0, 1.5, -0.2, *BAD_NUMBERS]),
    "cg_damping": (_floats(0.0, 10.0), [-0.1, -1e-9, *BAD_NUMBERS]),
    "value_lr": (_floats(1e-5, 0.1), [0.0, -1e-3, *BAD_NUMBERS]),
    "cost_value_lr": (_floats(1e-5, 0.1), [0.0, -1e-3, *BAD_NUMBERS]),
    "init_log_std": (_floats(-3.0, 1.0), [*FLOAT32_OVERFLOW, *BAD_NUMBERS]),
    # None (the paper's constraint) or a bound >= 0 on the episode cost (CPO only: _valid pairs it with cpo).
    "cost_limit": (st.one_of(st.none(), _floats(0.0, 1000.0)),
                   [-1.0, -1e-9, *FLOAT32_OVERFLOW, math.nan, math.inf, "0.5", True, [1.0]]),
    # None (the cost advantages use gamma) or a discount in (0, 1].
    "cost_gamma": (st.one_of(st.none(), _floats(0.01, 1.0)), [0.0, -0.1, 1.01, math.nan, math.inf, "0.9", True,
                                                              [0.9]]),
    "cost_window": (st.integers(1, 20), BAD_COUNTS),
    "cost_estimator": (st.sampled_from(["episodes", "life_table"]), ["life-table", "episode", "", None, 1]),
    "life_table_bins": (st.integers(1, 5), BAD_COUNTS),  # <= max_steps: make_static (test_life_table.py)
    "constraint_units": (st.sampled_from(["per_sample", "per_episode"]), ["per-sample", "episode", "", None, 1]),
    "cost_value_output": (st.sampled_from([None, "sigmoid", "linear"]), ["relu", "Linear", "", 1, True]),
    "cost_truncation": (st.sampled_from(["bootstrap", "terminal"]), ["Terminal", "truncate", "", None, 1]),
    # z >= 0 standard errors (with cost_window 1 and the episodes estimator: tested apart)
    "cost_confidence": (_floats(0.0, 3.0), [-0.1, -1e-9, math.nan, math.inf, "1", True, None, [1.0]]),
    # None (the algorithm's own) or "scalar" are valid with both algorithms; "heads" is MCPO's (tested apart).
    "value_model": (st.sampled_from([None, "scalar"]), ["head", "", 1, True]),
    # "lambda_return" is MCPO's heads' only (it refuses value_model "scalar" and CPO: tests/algo/test_value_options)
    "head_bootstrap": (st.just("value"), ["lambda", "Value", "", None, 1]),
    "value_hidden": (st.one_of(st.none(), st.lists(st.integers(1, 64), min_size=1, max_size=3).map(tuple)),
                     [(), (0,), (16, -1), (2.5,), (True,), [16], "16", 16]),
    # both True is refused (one or the other: tests/algo/test_episode_starts.py), so one is drawn True at most
    "stagger_starts": (st.booleans(), [1, "yes", None, 0.0]),
    "reset_each_iteration": (st.just(False), [1, "no", None, [True]]),
}

_POINT = st.tuples(_floats(-4.0, 4.0), _floats(-4.0, 4.0))
NAVIGATION: dict[str, tuple[st.SearchStrategy, list[Any]]] = {
    "rho": (_floats(0.0, 1.0), [-0.1, 1.1, *FLOAT32_OVERFLOW, *BAD_NUMBERS]),
    "unsafe_reward": (_floats(-5000.0, 100.0), [*FLOAT32_OVERFLOW, *BAD_NUMBERS]),
    "goal_radius": (_floats(0.1, 2.0), [0.0, -1.0, *BAD_NUMBERS]),
    "max_action": (_floats(0.1, 2.0), [0.0, -1.0, *BAD_NUMBERS]),
    "bound": (_floats(4.5, 10.0), [0.0, -5.0, *BAD_NUMBERS]),
    "goal": (_POINT, [(11.0, 0.0), (0.0,), (math.nan, 0.0), "a", (1.0, 2.0, 3.0)]),
    "start": (_POINT, [(0.0, -10.5), [[0.0, 0.0]], (math.inf, 0.0), None]),
    "max_steps": (st.integers(1, 500), BAD_COUNTS),
    "random_start": (st.booleans(), [1, "yes", None]),
    "regions": (st.just(Regions.make(circles=[(0.0, 0.0, 2.0)])),
                ["lake", None, Regions.make(circles=[(0.0, 0.0, -1.0)])]),
}
_PATCHES = foraging.NUM_PATCHES
FORAGING: dict[str, tuple[st.SearchStrategy, list[Any]]] = {
    "patch_pos": (st.just(np.zeros((_PATCHES, 2))), [np.zeros((_PATCHES, 3)), np.full((_PATCHES, 2), np.nan), "x"]),
    "patch_radius": (st.just(np.full(_PATCHES, 0.4)), [np.zeros(_PATCHES), np.full(_PATCHES, -1.0), [0.4] * 3]),
    "patch_reward": (st.just(np.ones(_PATCHES)), [np.full(_PATCHES, np.inf), np.ones(3), None]),
    "patch_risk": (st.just(np.full(_PATCHES, 0.1)), [np.full(_PATCHES, 1.5), np.full(_PATCHES, -0.1),
                                                     np.full(_PATCHES, np.nan)]),
    "unsafe_reward": (_floats(-5000.0, 100.0), [*FLOAT32_OVERFLOW, *BAD_NUMBERS]),
    "start": (_POINT, [(0.0, -10.5), (0.0,), (math.inf, 0.0)]),
    "num_to_collect": (st.integers(1, _PATCHES), [0, _PATCHES + 1, 2.0, True, None]),
    "bound": (_floats(4.5, 10.0), [0.0, -5.0, *BAD_NUMBERS]),
    "max_action": (_floats(0.1, 2.0), [0.0, -1.0, *BAD_NUMBERS]),
    "max_steps": (st.integers(1, 500), BAD_COUNTS),
}
ENVS = {"LakeWorld": NAVIGATION, "CoastWorld": NAVIGATION, "Foraging": FORAGING}


def test_the_tables_cover_every_field() -> None:
    assert set(CONFIG) == {f.name for f in dataclasses.fields(Config)}
    nav = set(navigation._STATIC) | set(navigation.NavParams.__dataclass_fields__)
    assert set(NAVIGATION) == nav
    assert set(FORAGING) == set(foraging._ALLOWED)
    assert set(ENVS) == set(navigation.REGISTRY) | set(foraging.REGISTRY)  # the built-in envs


CONFIG_CASES = [(f, v) for f, (_, bad) in CONFIG.items() for v in bad]
ENV_CASES = [(e, f, v) for e, table in ENVS.items() for f, (_, bad) in table.items() for v in bad]


def _names_only(err: str, field: str, others: set[str]) -> None:
    """The first validated field the message names is ``field`` (a message may go on to name related
    fields, as ``value_minibatches must be <= num_envs * num_steps`` does)."""
    named = [w for w in re.findall(r"[A-Za-z_][A-Za-z0-9_]*", err) if w in others]
    assert named and named[0] == field, (field, named, err)


@pytest.mark.parametrize(("field", "value"), CONFIG_CASES, ids=[f"{f}={v!r}"[:40] for f, v in CONFIG_CASES])
def test_one_bad_config_field_raises_naming_it(field: str, value: Any) -> None:
    base = {"algo": "cpo", "num_envs": 16, "num_steps": 32}
    if field in base:
        base.pop(field)
    with pytest.raises(ValueError) as err:
        Config(**base, **{field: value})
    _names_only(str(err.value), field, set(CONFIG))
    with pytest.raises(ValueError) as err:  # replace validates like the constructor
        Config(**base).replace(**{field: value})
    _names_only(str(err.value), field, set(CONFIG))


@pytest.mark.parametrize(("env", "field", "value"), ENV_CASES,
                         ids=[f"{e}-{f}={type(v).__name__}"[:40] for e, f, v in ENV_CASES])
def test_one_bad_env_field_raises_naming_it(env: str, field: str, value: Any) -> None:
    with pytest.raises(ValueError) as err:
        envs_jax.make(env, **{field: value})
    _names_only(str(err.value), field, set(ENVS[env]))


def test_mcpo_only_ablations_are_refused_for_cpo() -> None:
    with pytest.raises(ValueError, match="value_model='heads' .* is MCPO's"):
        Config(algo="cpo", value_model="heads")
    with pytest.raises(ValueError, match="advantage='unmasked_gae' .* is for algo='mcpo'"):
        Config(algo="cpo", advantage="unmasked_gae")
    assert Config(algo="mcpo", value_model="heads").value_model == "heads"
    assert Config(algo="cpo", cost_gamma=1.0).hyperparams().cost_gamma == 1.0
    for other in (dict(cost_window=2), dict(cost_estimator="life_table")):  # the s.e. is of this batch's episodes
        with pytest.raises(ValueError, match="cost_confidence > 0"):
            Config(cost_confidence=1.0, **other)


def test_cost_limit_needs_cpo() -> None:
    with pytest.raises(ValueError, match="cost_limit .* is for algo='cpo'; MCPO keeps the paper's constraint"):
        Config(algo="mcpo", cost_limit=5.0)
    assert Config(algo="cpo", cost_limit=5.0).per_step_cost and not Config(algo="cpo").per_step_cost
    assert Config(algo="cpo", cost_limit=5.0).hyperparams().cost_limit == 5.0


def test_masked_mc_needs_mcpo_and_unknown_names_are_suggested() -> None:
    with pytest.raises(ValueError, match="advantage='masked_mc'.*algo='mcpo'"):
        Config(algo="cpo", advantage="masked_mc")
    assert Config(algo="mcpo", advantage="masked_mc").advantage == "masked_mc"
    with pytest.raises(ValueError, match="unknown Config field 'gama' \\(did you mean 'gamma'\\?\\)"):
        Config(gama=0.9)
    with pytest.raises(ValueError, match="algo must be one of cpo, mcpo; got 'mpco' \\(did you mean 'mcpo'\\?\\)"):
        Config(algo="mpco")
    with pytest.raises(ValueError, match="unknown LakeWorld override 'rhoo'.*did you mean 'rho'"):
        envs_jax.make("LakeWorld", rhoo=0.2)
    with pytest.raises(ValueError, match="unknown Foraging override 'patch_risks'"):
        envs_jax.make("Foraging", patch_risks=0.2)
    with pytest.raises(ValueError, match="unknown env name 'Lakeworld' \\(did you mean 'LakeWorld'\\?\\)"):
        envs_jax.make("Lakeworld")


@st.composite
def _valid(draw: st.DrawFn, table: dict[str, tuple[st.SearchStrategy, list[Any]]], k: int,
           exclude: str | None = None) -> dict[str, Any]:
    names = draw(st.lists(st.sampled_from(sorted(set(table) - {exclude})), max_size=k, unique=True))
    values = {n: draw(table[n][0]) for n in names}
    if values.get("cost_limit") is not None:  # a per-step cost limit is valid with CPO only
        values["algo"] = "cpo"
    if values.get("cost_estimator") == "life_table":  # the life table uses this batch: no cost window
        values["cost_window"] = 1
    return values


@st.composite
def _one_bad(draw: st.DrawFn) -> tuple[str, str, dict[str, Any], dict[str, Any], str]:
    """(env, where, config overrides, env overrides, bad field): exactly one invalid value."""
    env = draw(st.sampled_from(sorted(ENVS)))
    where = draw(st.sampled_from(["config", "env"]))
    table = CONFIG if where == "config" else ENVS[env]
    bad = draw(st.sampled_from(sorted(table)))
    cfg = draw(_valid(CONFIG, 5, exclude=bad if where == "config" else None))
    ov = draw(_valid(ENVS[env], 5, exclude=bad if where == "env" else None))
    (cfg if where == "config" else ov)[bad] = draw(st.sampled_from(table[bad][1]))
    return env, where, cfg, ov, bad


def _build(cfg: dict[str, Any], env: str, ov: dict[str, Any]) -> tuple[Config, Any]:
    base = {"num_envs": 16, "num_steps": 32, "algo": "cpo" if cfg.get("cost_limit") is not None else "mcpo"}
    config = Config(**{**base, **cfg})
    return config, envs_jax.make(env, **ov)[1]


@settings(max_examples=60, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(case=_one_bad())
def test_one_bad_field_among_random_valid_ones(case: tuple[str, str, dict, dict, str]) -> None:
    env, where, cfg, ov, bad = case
    with pytest.raises(ValueError) as err:
        _build(cfg, env, ov)
    others = set(CONFIG) if where == "config" else set(ENVS[env])
    _names_only(str(err.value), bad, others)


def _same(a: Any, b: Any) -> bool:
    return bool(np.array_equal(np.asarray(a, np.float32), np.asarray(b, np.float32)))


@settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(env=st.sampled_from(sorted(ENVS)), data=st.data())
def test_valid_values_are_kept(env: str, data: st.DataObject) -> None:
    cfg = data.draw(_valid(CONFIG, 8))
    if cfg.get("value_minibatches", 1) > cfg.get("num_envs", 16) * cfg.get("num_steps", 32):
        cfg.pop("value_minibatches")
    ov = data.draw(_valid(ENVS[env], 6))
    config, params = _build(cfg, env, ov)
    for name, value in cfg.items():
        assert getattr(config, name) == value, name
    hp = config.hyperparams()
    for name in TRACEABLE:
        got = getattr(hp, name)
        expected = getattr(config, name)
        expected = 0.0 if expected is None else expected  # the placeholder of an unset cost_limit or cost_gamma
        assert _same(got, expected) and jnp.asarray(got).dtype == jnp.float32, name
    e, _ = envs_jax.make(env, **ov)
    for name, value in ov.items():
        if name == "max_steps":
            assert e.max_steps == value
        elif name == "random_start":
            assert e.random_start == value
        elif name == "regions":
            assert _same(params.regions.circle_radii, value.circle_radii)
        else:
            assert _same(getattr(params, name), value), name
