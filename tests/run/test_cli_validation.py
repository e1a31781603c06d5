"""``mcpo train``'s input validation, one bad flag at a time, every value-taking flag reached.

``BAD`` lists invalid values for every flag of ``mcpo train`` that takes a value (a test fails when the
parser has a flag the table does not cover). Each case is run in this process: it must end with exit code 2
and one line ``mcpo ...: error: ...`` whose first named flag or field is the bad one, before anything is
trained (no checkpoint appears). A hypothesis test then puts one bad flag among random valid ones (40
derandomised examples), so an error that blames another flag fails.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mcpo_jax import cli, cli_parser
from mcpo_jax.config import Config

TINY = ["train", "--iterations", "2", "--num-envs", "8", "--num-steps", "16", "--seeds", "2", "--set", "n_heads=2",
        "--quiet", "--jax-cache", "none"]
DIST = ["--coordinator", "127.0.0.1:1", "--num-processes", "2", "--process-id", "0"]

# flag -> [(extra arguments, the name the error must name first)]
BAD: dict[str, list[tuple[list[str], str]]] = {
    "--config": [(["--config", "{missing}"], "config"), (["--config", "{not_json}"], "config"),
                 (["--config", "{a_list}"], "config")],
    "--env": [(["--env", "Lake"], "env"), (["--env", ""], "env")],
    "--algo": [(["--algo", "ppo"], "algo"), (["--algo", ""], "algo")],
    "--advantage": [(["--advantage", "x"], "advantage"), (["--algo", "cpo", "--advantage", "masked_mc"], "advantage")],
    "--delta": [([f"--delta={v}"], "delta") for v in ("2", "0", "1", "nan", "-0.5", "x")],
    "--unsafe-reward": [([f"--unsafe-reward={v}"], "unsafe_reward") for v in ("inf", "-inf", "nan", "1e39", "x")],
    "--random-start": [(["--env", "Foraging", "--random-start"], "random_start")],
    "--seeds": [([f"--seeds={v}"], "seeds") for v in ("0", "-1", "x", "1.5")],
    "--seed0": [([f"--seed0={v}"], "seed0") for v in ("-1", "2.5", "x")],
    "--iterations": [([f"--iterations={v}"], "num_iterations") for v in ("0", "-1")]
    + [(["--iterations=x"], "iterations")],
    "--num-envs": [([f"--num-envs={v}"], "num_envs") for v in ("0", "-3")] + [(["--num-envs=x"], "num_envs")],
    "--num-steps": [([f"--num-steps={v}"], "num_steps") for v in ("0", "-1")] + [(["--num-steps=x"], "num_steps")],
    "--chunk": [([f"--chunk={v}"], "chunk") for v in ("0", "-2", "x")],
    "--set": [(["--set", "gamma=2"], "gamma"), (["--set", "gae_lambda=1.5"], "gae_lambda"),
              (["--set", "cg_damping=-1"], "cg_damping"), (["--set", "hidden=[8,0]"], "hidden"),
              (["--set", "n_head=4"], "n_head"), (["--set", "n_heads"], "set")],
    "--eval-episodes": [([f"--eval-episodes={v}"], "eval_episodes") for v in ("-1", "x")],
    "--devices": [([f"--devices={v}"], "devices") for v in ("0", "-1", "99")],
    "--env-set": [(["--env-set", "rho=2"], "rho"), (["--env-set", "rho"], "env_set"),
                  (["--env-set", "max_steps=0"], "max_steps")],
    "--vmap-rows": [([f"--vmap-rows={v}"], "vmap_rows") for v in ("0", "-2", "x")],
    "--out": [(["--out", "{a_file}"], "out")],
    "--log": [(["--log", "csv"], "log")],
    "--host-devices": [([f"--host-devices={v}"], "host_devices") for v in ("0", "x")],
    "--coordinator": [(["--coordinator", v, *DIST[2:]], "coordinator") for v in ("nohostport", "127.0.0.1:0",
                                                                                  "127.0.0.1:99999")],
    "--num-processes": [([*DIST[:2], "--num-processes", "0", "--process-id", "0"], "num_processes")],
    "--process-id": [([*DIST[:4], "--process-id", v], "process_id") for v in ("2", "-1")],
    "--heartbeat-timeout": [([*DIST, f"--heartbeat-timeout={v}"], "heartbeat_timeout") for v in ("0", "-1")],
    "--jax-cache": [(["--jax-cache", "{a_file}/cache"], "jax_cache")],
}
# Flags without a value: nothing to get wrong (they are switches).
SWITCHES = {"--fast-compile", "--force", "--quiet", "--distributed"}


def _train_parser() -> argparse.ArgumentParser:
    sub = next(a for a in cli_parser.build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices["train"]


def test_the_table_covers_every_flag_of_train() -> None:
    flags = {a.option_strings[-1] for a in _train_parser()._actions if a.option_strings and a.dest != "help"}
    assert flags == set(BAD) | SWITCHES


def _names() -> set[str]:
    flags = {a.option_strings[-1] for a in _train_parser()._actions if a.option_strings}
    return ({f.lstrip("-").replace("-", "_") for f in flags} | {f.name for f in dataclasses.fields(Config)}
            | {"num_iterations", "n_head", "env", "set", "rho", "max_steps"})


def _first_named(err: str) -> str | None:
    text = re.sub(r"--([a-z0-9-]+)", lambda m: m.group(1).replace("-", "_"), err)
    names = _names()
    return next((w for w in re.findall(r"[A-Za-z_][A-Za-z0-9_]*", text) if w in names), None)


def _files(tmp: Path) -> dict[str, str]:
    (tmp / "a_file").write_text("x")
    (tmp / "not_json.json").write_text("{ nope")
    (tmp / "a_list.json").write_text(json.dumps([1, 2]))
    return {"missing": str(tmp / "missing.json"), "not_json": str(tmp / "not_json.json"),
            "a_list": str(tmp / "a_list.json"), "a_file": str(tmp / "a_file")}


def _run(args: list[str], tmp: Path, capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    files = _files(tmp)
    args = [a.format(**files) for a in args]
    out = [] if "--out" in args else ["--out", str(tmp / "run")]
    try:
        rc = cli.main([*TINY, *args, *out])
    except SystemExit as e:  # argparse's own errors (a value of the wrong type)
        rc = int(e.code)
    err = capsys.readouterr().err.strip()
    return rc, err


CASES = [(flag, args, name) for flag, cases in BAD.items() for args, name in cases]


@pytest.mark.parametrize(("flag", "args", "name"), CASES, ids=[" ".join(a)[:40] for _, a, _ in CASES])
def test_one_bad_flag_is_refused_naming_it(flag: str, args: list[str], name: str, tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    rc, err = _run(args, tmp_path, capsys)
    assert rc == 2, (rc, err)
    last = err.splitlines()[-1]
    assert re.match(r"mcpo( \w+)?: error: ", last), err
    assert "Traceback" not in err, err
    assert _first_named(last) == name, (name, last)
    assert not (tmp_path / "run" / "checkpoint.npz").exists()


VALID = {
    "--env": st.sampled_from(["LakeWorld", "CoastWorld"]), "--algo": st.sampled_from(["cpo", "mcpo"]),
    "--delta": st.floats(0.05, 0.95).map(str), "--unsafe-reward": st.floats(-1000.0, 0.0).map(str),
    "--seeds": st.integers(1, 4).map(str), "--seed0": st.integers(0, 100).map(str),
    "--iterations": st.integers(1, 3).map(str), "--num-envs": st.integers(4, 16).map(str),
    "--num-steps": st.integers(8, 32).map(str), "--chunk": st.integers(1, 3).map(str),
    "--eval-episodes": st.integers(0, 8).map(str),
}
# Bad cases that stay bad whatever valid values surround them (not --devices 99 after --seeds 1, ...).
MIXABLE = [c for c in CASES if c[0] in VALID or c[0] in ("--set", "--log", "--config")]


@settings(max_examples=40, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(case=st.sampled_from(MIXABLE), data=st.data())
def test_one_bad_flag_among_random_valid_ones(case: tuple[str, list[str], str], data: st.DataObject,
                                              tmp_path_factory: pytest.TempPathFactory,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    flag, bad, name = case
    others = data.draw(st.lists(st.sampled_from(sorted(set(VALID) - {flag, "--algo" if flag == "--advantage"
                                                                     else flag})), max_size=5, unique=True))
    args = [a for f in others for a in (f, data.draw(VALID[f]))]
    rc, err = _run([*args, *bad], tmp_path_factory.mktemp("case"), capsys)
    assert rc == 2, (rc, err)
    assert _first_named(err.splitlines()[-1]) == name, (name, err)
