"""FLOP counts of jitted functions: XLA's cost analysis, corrected for loop trip counts.

XLA's ``compiled.cost_analysis()`` counts the body of a ``while`` loop once, whatever its trip count, and a
``conditional`` as its most expensive branch. Every ``lax.scan`` (and ``fori_loop`` with static bounds)
lowers to such a loop, so :func:`corrected_cost` walks the function's jaxpr and, for a loop of ``L`` trips
whose body XLA counts ``c`` times (1; ``u + L mod u`` when unrolled ``u`` times; ``L`` fully unrolled), adds
``(L - c) * X(body) + L * E(body)``: ``X(body)`` is XLA's count of the body compiled alone, ``E(body)`` the
same correction inside the body (nested loops). A ``cond`` is counted at its costliest (``conds="max"``) or
cheapest (``"min"``) branch; calls (``jit``, ``custom_jvp``, ``custom_vmap``) are recursed into; ``while``
loops of unknown trip count are counted once and reported. ``mcpo_jax.bench`` uses it per phase of the
update; ``tests/run/test_bench.py`` checks it against hand counts.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
from jax.extend import core as jcore


class Cost(NamedTuple):
    flops: float
    transcendentals: float

    def __add__(self, other: Any) -> Cost:  # type: ignore[override]
        return Cost(self.flops + other.flops, self.transcendentals + other.transcendentals)

    def __sub__(self, other: Any) -> Cost:
        return Cost(self.flops - other.flops, self.transcendentals - other.transcendentals)

    def scale(self, factor: float) -> Cost:
        return Cost(self.flops * factor, self.transcendentals * factor)


ZERO = Cost(0.0, 0.0)
#: XLA's counts of loop bodies and branches compiled alone, by jaxpr text (:func:`jaxpr_xla_cost`).
_BODY_COSTS: dict[str, Cost] = {}


def xla_cost(compiled: Any) -> Cost:
    """FLOPs and transcendentals of ``compiled`` (``jax.stages.Compiled``) as XLA's cost analysis counts them
    (loop bodies once). ``cost_analysis()`` is a dict, or a list of dicts (one per program) in some jax
    versions; the entries are summed."""
    analysis = compiled.cost_analysis()
    entries = [analysis] if isinstance(analysis, dict) else list(analysis or [])
    flops = sum(float(e.get("flops", 0.0)) for e in entries if e)
    trans = sum(float(e.get("transcendentals", 0.0)) for e in entries if e)
    return Cost(max(flops, 0.0), max(trans, 0.0))


def _closed(jaxpr: Any) -> Any:
    return jaxpr if isinstance(jaxpr, jcore.ClosedJaxpr) else jcore.ClosedJaxpr(jaxpr, [])


def jaxpr_xla_cost(closed: Any, cache: dict[str, Cost] | None = None, options: dict[str, Any] | None = None) -> Cost:
    """XLA's count (loop bodies once) of a closed jaxpr compiled on its own. ``cache`` (default: this
    module's, for the whole process) is keyed by the jaxpr's text (equations and shapes; constants' values do
    not change the count) and the compiler options, so equal bodies, e.g. of the two CG solves or of two
    traces of one function, compile once."""
    closed = _closed(closed)
    cache = _BODY_COSTS if cache is None else cache
    key = f"{options!r}\n{closed}"
    if key not in cache:
        args = [jax.ShapeDtypeStruct(v.aval.shape, v.aval.dtype, weak_type=getattr(v.aval, "weak_type", False))
                for v in closed.jaxpr.invars]
        cache[key] = xla_cost(jax.jit(jcore.jaxpr_as_fun(closed)).lower(*args).compile(options))
    return cache[key]


def counted_trips(length: int, unroll: Any) -> int:
    """How many times XLA's cost analysis counts the body of a scan of ``length`` trips unrolled ``unroll``
    times: the lowered loop body holds ``unroll`` copies and a remainder of ``length mod unroll`` more."""
    length = int(length)
    u = length if unroll is True else max(1, int(unroll or 1))
    return length if u >= length else u + length % u


def _sub_jaxprs(value: Any) -> list[Any]:
    if isinstance(value, (jcore.ClosedJaxpr, jcore.Jaxpr)):
        return [value]
    if isinstance(value, (tuple, list)):
        return [j for v in value for j in _sub_jaxprs(v)]
    return []


def loop_correction(jaxpr: Any, conds: str = "max", cache: dict[str, Cost] | None = None,
                    notes: list[str] | None = None, options: dict[str, Any] | None = None) -> Cost:
    """``T - X`` for ``jaxpr``: what executing its loops ``trip count`` times (and its conds by ``conds``:
    ``"max"`` every costliest branch, ``"min"`` every cheapest) adds to XLA's count ``X``. See the module
    docstring. ``notes`` collects one line per loop or cond found; ``options``: XLA compiler options of the
    bodies compiled alone."""
    if conds not in ("max", "min"):
        raise ValueError(f"conds must be 'max' or 'min', got {conds!r}")
    cache = _BODY_COSTS if cache is None else cache
    notes = [] if notes is None else notes
    inner = jaxpr.jaxpr if isinstance(jaxpr, jcore.ClosedJaxpr) else jaxpr
    extra = ZERO
    for eqn in inner.eqns:
        name = eqn.primitive.name
        if name == "scan":
            body = eqn.params["jaxpr"]
            length = int(eqn.params["length"])
            counted = counted_trips(length, eqn.params.get("unroll", 1))
            x_body = jaxpr_xla_cost(body, cache, options)
            e_body = loop_correction(body, conds, cache, notes, options)
            notes.append(f"scan x{length}")
            extra = extra + x_body.scale(length - counted) + e_body.scale(length)
        elif name == "cond":
            branches = eqn.params["branches"]
            xs = [jaxpr_xla_cost(b, cache, options) for b in branches]
            ts = [x + loop_correction(b, conds, cache, notes, options) for x, b in zip(xs, branches, strict=True)]
            pick = max if conds == "max" else min
            chosen = pick(ts, key=lambda c: c.flops)
            counted = max(xs, key=lambda c: c.flops)
            notes.append(f"cond ({conds})")
            extra = extra + chosen - counted
        elif name == "while":
            notes.append("while (trip count unknown: counted once)")
            extra = extra + loop_correction(eqn.params["body_jaxpr"], conds, cache, notes, options)
        else:
            for value in eqn.params.values():
                for sub in _sub_jaxprs(value):
                    extra = extra + loop_correction(sub, conds, cache, notes, options)
    return extra


def corrected_cost(fn: Callable[..., Any], *args: Any, conds: str = "max", compiled: Any = None,
                   traced: Any = None, cache: dict[str, Cost] | None = None,
                   options: dict[str, Any] | None = None) -> dict[str, Any]:
    """FLOPs and transcendentals of ``jax.jit(fn)(*args)`` with every loop counted at its trip count.

    Returns ``flops``, ``transcendentals`` (corrected), ``xla_flops``, ``xla_transcendentals`` (XLA's count
    of the whole program, loop bodies once), ``loops`` (the loops and conds found, e.g. ``"scan x100"``) and
    ``uncorrected`` (``while`` loops of unknown trip count). ``traced`` (``jax.jit(fn).trace(*args)``) and
    ``compiled`` (its compiled program), if at hand, are used instead of tracing and compiling again;
    ``cache``: body counts already known (:func:`jaxpr_xla_cost`); ``options``: XLA compiler options (they
    change compile and run times, not the counts)."""
    if traced is None:
        traced = jax.jit(fn).trace(*args)
    if compiled is None:
        compiled = traced.lower().compile(options)
    base = xla_cost(compiled)
    notes: list[str] = []
    extra = loop_correction(traced.jaxpr, conds, cache, notes, options)
    total = base + extra
    return {"flops": total.flops, "transcendentals": total.transcendentals, "xla_flops": base.flops,
            "xla_transcendentals": base.transcendentals, "loops": _summarise(notes),
            "uncorrected": sum(n.startswith("while") for n in notes)}


def _summarise(notes: Sequence[str]) -> list[str]:
    counts: dict[str, int] = {}
    for n in notes:
        counts[n] = counts.get(n, 0) + 1
    return [n if k == 1 else f"{k} x {n}" for n, k in counts.items()]
