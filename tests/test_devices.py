"""Seeds split over several devices: validation, results against one device, resume on the same count.

Several devices on this CPU come from ``--host-devices`` (``--xla_force_host_platform_device_count``),
which must be set before JAX starts, so the multi-device runs are ``mcpo train`` subprocesses.
"""

from __future__ import annotations

import json
import subprocess
import sys

import jax
import numpy as np
import pytest

from mcpo_jax.runs import seed_sharding

SMALL = ["--env", "LakeWorld", "--algo", "mcpo", "--seeds", "2", "--iterations", "2", "--num-envs", "16",
         "--num-steps", "32", "--chunk", "1", "--quiet", "--set", "n_heads=4", "--set", "value_epochs=2",
         "--set", "value_minibatches=2", "--set", "cg_iters=5", "--set", "line_search_steps=5"]


def test_seed_sharding_validates_before_anything_runs():
    n = len(jax.devices())
    assert seed_sharding(3) is None or n > 1
    with pytest.raises(ValueError, match="devices must be an integer in"):
        seed_sharding(4, n + 1)
    with pytest.raises(ValueError, match="devices must be an integer in"):
        seed_sharding(4, 0)
    if n == 1:
        assert seed_sharding(4, 1) is None


def _train(args, env):
    return subprocess.run([sys.executable, "-m", "mcpo_jax.cli", "train", *SMALL, *args], env=env,
                          capture_output=True, text=True, check=False)


def test_two_host_devices_train_like_one_and_resume_only_on_the_same_count(tmp_path, sub_env):
    one, two = tmp_path / "one", tmp_path / "two"
    r1 = _train(["--out", str(one), "--devices", "1"], sub_env)
    assert r1.returncode == 0, r1.stderr[-2000:]
    r2 = _train(["--out", str(two), "--host-devices", "2", "--devices", "2"], sub_env)
    assert r2.returncode == 0, r2.stderr[-2000:]
    spec1 = json.loads((one / "config.json").read_text())
    spec2 = json.loads((two / "config.json").read_text())
    assert "devices" not in spec1 and spec2["devices"] == 2
    m1 = json.loads((one / "metrics.json").read_text())
    m2 = json.loads((two / "metrics.json").read_text())
    # Same seeds, same maths; a smaller batch per device may round differently in the last bits.
    for name in ("unsafe_prob", "num_episodes", "optim_case", "accepted"):
        np.testing.assert_allclose(np.asarray(m2[name]), np.asarray(m1[name]), rtol=1e-6, err_msg=name)
    np.testing.assert_allclose(np.asarray(m2["return"]), np.asarray(m1["return"]), rtol=1e-3)
    # The checkpoint belongs to a 2-device run: resuming it on one device is refused, on two it is done.
    again = _train(["--out", str(two), "--devices", "1"], sub_env)
    assert again.returncode == 2 and "different run" in again.stderr
    same = _train(["--out", str(two), "--host-devices", "2"], sub_env)
    assert same.returncode == 0, same.stderr[-2000:]
    assert json.loads((two / "metrics.json").read_text()) == m2
    bad = _train(["--out", str(tmp_path / "bad"), "--devices", "3"], sub_env)
    assert bad.returncode == 2 and "devices must be an integer in [1, 1]" in bad.stderr
