"""Several processes, one run: ``jax.distributed`` for ``mcpo train``, ``sweep`` and ``reproduce``.

Every process runs the same command with its own ``--process-id`` (or none under SLURM, Open MPI or
Kubernetes, where JAX finds the coordinator, the process count and the process id itself).
:func:`initialize` connects them before anything starts JAX's backends. After that ``jax.devices()`` lists
the devices of every process, the runner shards the rows (seeds x grid points) over all of them, each
process builds only the shards of its own devices, and the results come back to every process with
``process_allgather`` (:mod:`mcpo_jax.runner.devices`). Only process 0 (:func:`is_writer`) writes files; every
process reads the checkpoint on resume, and :func:`agree` checks that they read the same one.

Faults. Each process sends the coordinator (which runs in process 0) a heartbeat. A process that is killed
stops them, and then the others stop within ``timeout`` seconds (the heartbeat timeout, default
:data:`DEFAULT_TIMEOUT_S`): at once when they wait on the dead process in a collective (the connection
closes; ``mcpo`` then prints one line naming the cause and exits with code 1), at the latest when the
coordinator misses its heartbeats (JAX's runtime then aborts the process, exit code 134, with a message that
another task died). If process 0 dies, the others lose the coordinator as well and stop at once. Processes
that have not all connected within :data:`INIT_TIMEOUT_S` abort the same way. Rerunning every process with
the same command resumes from the last checkpoint. At the end, :func:`finish` waits until every process is
done (process 0 may still be writing figures) and shuts the runtime down, so that a slow writer is not taken
for a dead one. A process that hangs while alive is not detected.

On the CPU the cross-process collectives are JAX's gloo (TCP) implementation, selected here unless another
is configured.
"""

from __future__ import annotations

import hashlib
import ipaddress
import json
import os
import re
import sys
from typing import Any

#: Seconds without a heartbeat after which a process counts as dead and the others stop.
DEFAULT_TIMEOUT_S = 60
#: Seconds every process waits for all of them to connect at the start.
INIT_TIMEOUT_S = 300
#: The flags of the command line, for messages.
FLAGS = "--coordinator HOST:PORT --num-processes N --process-id I"

_HOST = re.compile(r"^[A-Za-z0-9]([A-Za-z0-9.-]*[A-Za-z0-9])?$")


def parse_coordinator(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[IPv6]:PORT`` for an IPv6 address) as ``(host, port)``; raises ``ValueError`` naming
    ``--coordinator`` for anything else."""
    bad = (f"--coordinator must be HOST:PORT (a host name or IP address of process 0, and a free port in "
           f"1..65535, e.g. 127.0.0.1:12345 or [::1]:12345), got {text!r}")
    if not isinstance(text, str) or ":" not in text:
        raise ValueError(bad)
    host, _, port_text = text.strip().rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        try:
            ipaddress.IPv6Address(host[1:-1])
        except ValueError:
            raise ValueError(bad) from None
    elif not _HOST.match(host):
        raise ValueError(bad)
    if not port_text.isdigit() or not 1 <= int(port_text) <= 65535:
        raise ValueError(bad)
    return host, int(port_text)


def check(coordinator: str | None, num_processes: int | None, process_id: int | None,
          timeout: int = DEFAULT_TIMEOUT_S) -> None:
    """Validate the flags of a multi-process run: all three of ``coordinator``, ``num_processes`` and
    ``process_id``, or none of them (JAX then detects them). Raises ``ValueError`` naming the flag and the
    allowed values."""
    given = {"--coordinator": coordinator, "--num-processes": num_processes, "--process-id": process_id}
    if any(v is not None for v in given.values()) and any(v is None for v in given.values()):
        missing = ", ".join(k for k, v in given.items() if v is None)
        raise ValueError(f"{missing} missing: give all of {FLAGS}, or none of them (a bare --distributed) "
                         f"to let JAX find them under SLURM, Open MPI or Kubernetes")
    if isinstance(timeout, bool) or not isinstance(timeout, int) or timeout < 1:
        raise ValueError(f"--heartbeat-timeout must be an integer number of seconds >= 1, got {timeout!r}")
    if coordinator is None:
        return
    parse_coordinator(coordinator)
    if isinstance(num_processes, bool) or not isinstance(num_processes, int) or num_processes < 1:
        raise ValueError(f"--num-processes must be an integer >= 1, got {num_processes!r}")
    if isinstance(process_id, bool) or not isinstance(process_id, int) or not 0 <= process_id < num_processes:
        raise ValueError(f"--process-id must be an integer in [0, {num_processes - 1}] "
                         f"(--num-processes {num_processes}), got {process_id!r}")


def initialize(coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None,
               *, timeout: int = DEFAULT_TIMEOUT_S) -> None:
    """Join a multi-process run (``jax.distributed.initialize``); see the module docstring. Must run before
    anything starts JAX's backends; raises ``ValueError`` otherwise, for bad flags (:func:`check`), and when
    nothing was given and no cluster was detected."""
    check(coordinator, num_processes, process_id, timeout)
    import jax
    from jax._src import xla_bridge  # no public API tells whether the backends have started

    if xla_bridge.backends_are_initialized():
        raise ValueError("--distributed must be set up before JAX starts its backends")
    if not jax.config.jax_cpu_collectives_implementation:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    if coordinator is not None:  # said first: a process that cannot join is ended by JAX's runtime, not Python
        print(f"mcpo: process {process_id} of {num_processes} joining {coordinator} (waiting up to "
              f"{INIT_TIMEOUT_S} s for every process)", file=sys.stderr, flush=True)
    try:
        jax.distributed.initialize(coordinator, num_processes, process_id, initialization_timeout=INIT_TIMEOUT_S,
                                   heartbeat_timeout_seconds=timeout, shutdown_timeout_seconds=timeout)
    except ValueError as err:
        if coordinator is None and ("should be defined" in str(err) or "must be defined" in str(err)):
            raise ValueError(f"--distributed found no cluster to join (SLURM, Open MPI, Kubernetes or a TPU "
                             f"pod); outside one, give {FLAGS}") from None
        raise
    print(f"mcpo: process {jax.process_index()} of {jax.process_count()} "
          f"({jax.local_device_count()} of {jax.device_count()} devices here); a process that dies stops the "
          f"others within {timeout} s", file=sys.stderr, flush=True)


def is_initialized() -> bool:
    """Whether this process is part of a multi-process run (without starting JAX's backends)."""
    import jax

    return bool(jax.distributed.is_initialized())


def is_writer() -> bool:
    """Whether this process writes the files of a run: process 0 (the only process of a plain run)."""
    import jax

    return jax.process_index() == 0


def agree(value: Any, what: str) -> None:
    """Check that every process holds the same ``value`` (an integer or a string); raises ``ValueError``
    with ``what`` and each process's value otherwise. Does nothing in a single-process run. Every process
    must call it at the same point: it is a collective."""
    import jax

    if jax.process_count() == 1:
        return
    import numpy as np
    from jax.experimental import multihost_utils

    data = np.frombuffer(str(value).encode("utf-8")[:4096].ljust(4096, b"\0"), np.uint8)
    every = np.asarray(multihost_utils.process_allgather(data))
    if (every == every[0]).all():
        return
    values = [bytes(row).rstrip(b"\0").decode("utf-8", "replace") for row in every]
    raise ValueError(f"the processes of this run disagree on {what}: "
                     + ", ".join(f"process {i}: {v}" for i, v in enumerate(values))
                     + "; every process must see the same files (a shared run folder) and run the same command")


def agree_on_start(spec: Any, done: int) -> None:
    """:func:`agree` on where a run starts: its spec (a digest of its JSON) and the iteration its checkpoint
    holds (0 for a fresh start)."""
    digest = hashlib.sha256(json.dumps(spec, sort_keys=True, default=str).encode("utf-8")).hexdigest()[:12]
    agree(f"iteration {done} of run {digest}", "where the run starts (the run's spec digest and the checkpoint's "
                                               "iteration)")


def any_signal(signum: int | None) -> int | None:
    """The stop signal some process of the run received (``signum`` here, or another process's), so that
    every process stops at the same chunk; ``signum`` itself in a single-process run. A collective: every
    process calls it at the same point (the end of every chunk)."""
    import jax

    if jax.process_count() == 1:
        return signum
    import numpy as np
    from jax.experimental import multihost_utils

    every = np.asarray(multihost_utils.process_allgather(np.asarray([signum or 0], np.int32)))
    got = [int(s) for s in every.ravel() if s]
    return got[0] if got else None


def finish() -> None:
    """Wait until every process is done, then leave the multi-process runtime. Does nothing outside one."""
    if not is_initialized():
        return
    import jax
    from jax.experimental import multihost_utils

    multihost_utils.sync_global_devices("mcpo: done")
    jax.distributed.shutdown()


def stopped(err: BaseException) -> str:
    """The message ``mcpo`` prints when a multi-process run fails in this process: the error and what to do."""
    import jax

    first = " ".join(str(err).split())[:400]
    return (f"process {jax.process_index()} of {jax.process_count()} stopped: {type(err).__name__}: {first}. "
            f"If another process died, this is the consequence: rerun every process with the same command to "
            f"resume from the last checkpoint")


def exit_now(code: int) -> None:
    """End this process at once with ``code``, skipping JAX's shutdown barrier, which would wait up to the
    heartbeat timeout for processes that may be dead. Output is flushed first."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
