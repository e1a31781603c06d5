"""Smoke test of the benchmark entry: tiny sizes, JSON written atomically, table printed."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mcpo_jax import bench


def test_bench_main_writes_json_and_table(tmp_path, capsys) -> None:
    out = tmp_path / "bench.json"
    result = bench.main(["--what", "env", "--envs", "LakeWorld", "--num-envs", "3", "--num-steps", "5",
                         "--repeats", "1", "--out", str(out)])
    data = json.loads(out.read_text())
    assert [p.name for p in tmp_path.iterdir()] == ["bench.json"]  # no temporary file left behind
    (row,) = data["env"]
    assert row == result["env"][0]
    assert row["env"] == "LakeWorld" and row["num_envs"] == 3 and row["num_steps"] == 5
    assert row["env_steps"] == 15
    assert row["compile_s"] > 0 and row["steady_s"] > 0 and row["peak_rss_mib"] > 0
    assert row["steps_per_s"] == pytest.approx(15 / row["steady_s"])
    printed = capsys.readouterr().out
    assert "| env | envs | steps |" in printed and "| LakeWorld | 3 | 5 |" in printed


def test_steps_are_capped_by_max_env_steps() -> None:
    assert [bench.steps_for(n, 1000, 2**24, 16) for n in (1, 4096, 65536)] == [1000, 1000, 256]
    assert bench.steps_for(2**30, 1000, 2**24, 16) == 16  # never below min_steps ...
    assert bench.steps_for(2**30, 8, 2**24, 16) == 8  # ... unless num_steps itself is smaller


@pytest.mark.parametrize(
    "argv", [["--what", "nonsense"], ["--envs", "Nope"], ["--num-envs", "0"], ["--num-steps", "0"],
             ["--what", "train", "--numerics", "fast"], ["--what", "train", "--host-devices", "0"]]
)
def test_bench_rejects_bad_arguments(argv, tmp_path) -> None:
    with pytest.raises(SystemExit):
        bench.main([*argv, "--out", str(tmp_path / "x.json")])
    assert not (tmp_path / "x.json").exists()


def test_line_search_evaluations_counts_the_stages_the_neediest_seed_of_each_device_needs() -> None:
    from mcpo_jax.bench import line_search_evaluations

    # Two seeds, three iterations. Seed 0 takes j = 0, 1, 6; seed 1 takes j = 0, 0 and then nothing passes.
    # Stages for 10 candidates, first 2: [0, 2), [2, 4), [4, 8), [8, 10): j = 0, 1 need 2 candidates,
    # j = 6 needs 8, "none" needs all 10.
    step_frac = np.array([[1.0, 0.8, 0.8**6], [1.0, 1.0, 0.0]])
    accepted = np.array([[1, 1, 1], [1, 1, 0]])
    assert line_search_evaluations(step_frac, accepted, 10, 2, groups=1) == pytest.approx((2 + 2 + 10) / 3)
    assert line_search_evaluations(step_frac, accepted, 10, 2, groups=2) == pytest.approx(
        ((2 + 2 + 8) / 3 + (2 + 2 + 10) / 3) / 2)
    assert line_search_evaluations(step_frac, accepted, 10, 0, groups=1) == 10.0
