"""Which parts of the update make a row's bits depend on the rows beside it? ``python scripts/row_independence.py``

For CPO and MCPO on LakeWorld (16 envs x 32 steps, 4 seeds, from the state after 2 iterations), each phase of
one update (``mcpo_jax.algo.update``'s own functions) is computed on the same inputs three ways and compared with the
phase of seed 3 computed alone (jitted on its own):

* ``vmap``: ``jax.jit(jax.vmap(phase))`` over the 4 seeds, row 3;
* ``shard_map``: one program over a mesh of 2 host devices, each mapping its 2 rows (``jax.lax.map``), row 3;
* ``map``: ``jax.jit(jax.lax.map(phase))`` over the 4 seeds on one device, row 3 (the runner's form).

It prints the largest absolute difference per phase (0 means the same bits). The table of one run is in
docs/design.md ("Bits that depend only on config and seed").
"""

from __future__ import annotations

import os

os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2".strip()

import jax  # noqa: E402  (the host device count must be set before JAX starts)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import Mesh, NamedSharding, PartitionSpec  # noqa: E402

import envs_jax  # noqa: E402
from mcpo_jax.algo import update as upd
from mcpo_jax.config import Config  # noqa: E402
from mcpo_jax.report import markdown  # noqa: E402


def _max_diff(a, b) -> float:
    return max((float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64)), initial=0.0))
                for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True)),
               default=0.0)


def _row(tree, i: int):
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[i], tree)


def main() -> None:
    mesh = Mesh(np.asarray(jax.devices()[:2]), ("rows",))
    sharding = NamedSharding(mesh, PartitionSpec("rows"))
    print("\n".join(markdown.table(("algo", "phase", "vmap", "shard_map (2 devices)", "map (the runner)"), [],
                                   align=("---", "---", "---:", "---:", "---:"))))
    for algo in ("cpo", "mcpo"):
        config = Config(algo=algo, num_envs=16, num_steps=32)
        env, ep = envs_jax.make("LakeWorld")
        static = upd.make_static(config, env, ep)
        hp = config.hyperparams()
        keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(4))
        start = jax.jit(lambda ks, static=static, hp=hp, ep=ep: jax.lax.map(
            lambda k: upd.run_updates(static, hp, ep, upd.init(static, k, hp, ep), 2)[0], ks))
        states = jax.device_get(start(keys))
        k_roll = jax.device_get(jax.vmap(lambda k: jax.random.split(k, 3)[1])(states.key))

        def phase(name, fn, *args, algo=algo):
            alone = jax.device_get(jax.jit(fn)(*(_row(a, 3) for a in args)))
            vmapped = jax.device_get(jax.jit(jax.vmap(fn))(*args))
            mapped = jax.device_get(jax.jit(lambda *a: jax.lax.map(lambda x: fn(*x), a))(*args))
            sharded_fn = jax.shard_map(lambda *a: jax.lax.map(lambda x: fn(*x), a), mesh=mesh,
                                       in_specs=PartitionSpec("rows"), out_specs=PartitionSpec("rows"),
                                       check_vma=False)
            sharded = jax.device_get(jax.jit(sharded_fn, in_shardings=sharding, out_shardings=sharding)(*args))
            print(markdown.table_row((algo, name, *(f"{_max_diff(_row(r, 3), alone):.2g}"
                                                    for r in (vmapped, sharded, mapped)))))
            return mapped

        def collect(s, k, static=static, ep=ep):
            return upd.collect(static, s.params["policy"], s.env, ep, k)

        _, batch, stats = phase("collect", collect, states, k_roll)
        est = phase("estimate", lambda s, b, x, static=static, hp=hp: upd.estimate(static, hp, s, b, x),
                    states, batch, stats)
        def policy_batch(a, static=static):
            return upd.policy_batch(static, upd.network(a[0].params["policy"]), a[1])

        pb = jax.device_get(jax.jit(lambda xs: jax.lax.map(policy_batch, xs))((states, est)))

        def grads(s, p, static=static):
            return upd.surrogate_gradients(static, upd.network(s.params["policy"]), p)

        g = phase("surrogate_gradients", grads, states, pb)[0]

        def solve(s, p, g, static=static, hp=hp):
            fvp = upd.fisher_product(static, upd.network(s.params["policy"]), p, hp.cg_damping)
            return upd.conjugate_gradient(static, fvp, g)

        phase("fisher_product + conjugate_gradient", solve, states, pb, g)
        phase("policy_step", lambda s, e, static=static, hp=hp: upd.policy_step(static, hp, s.params["policy"], e),
              states, est)
        phase("fit_values", lambda s, e, k, static=static, hp=hp: upd.fit_values(static, hp, s, e, k),
              states, est, k_roll)
        phase("update", lambda s, static=static, hp=hp, ep=ep: upd.update(static, hp, ep, s), states)


if __name__ == "__main__":
    main()
