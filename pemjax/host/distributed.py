"""One training over several processes (and hosts) with JAX's multi-process runtime.

Every process runs the same program (``python -m pemjax train ... --distributed``); together they
see one global device mesh, and the run axis (seeds x sweep points, ``pemjax.host.devices``) is sharded
over all of its devices. Each process computes its own runs; after every chunk the chunk's metrics
and evaluations (a few kB) are gathered to every process, and process 0 alone writes the run
directory. Checkpoints are written by orbax, each process its own shards, into the same directory:
the run directory must be on a file system every process sees (always true on one host).

Starting: ``initialize`` takes the coordinator address (``HOST:PORT`` of process 0), the number of
processes and this process's id from its arguments, else from ``JAX_COORDINATOR_ADDRESS``,
``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID``; what is still missing JAX detects from the cluster
(SLURM, Open MPI, Kubernetes). CPU processes exchange data through gloo over TCP.

A process that dies while the others wait for it in a collective (the gather after a chunk, a
checkpoint barrier) closes its connections: each survivor raises ``PeerLost``, one line naming the
fix, and the CLI exits at once (status 4) instead of waiting in JAX's shutdown barrier. A process
that dies while the others compute a chunk is noticed by JAX's coordination service (at once for
the coordinator, after ``heartbeat_timeout`` seconds for another process), which terminates the
survivors with its own message. A process that fails on its own (a bad file, a full disk) exits at
once too (``pemjax.cli``), so the others stop at their next collective. A process that hangs
while its runtime still sends heartbeats is not detected: the others wait for it. The newest
checkpoint with a manifest stays valid in every case (it counts only once every process has
written it)."""
from __future__ import annotations

import os
from contextlib import contextmanager
from typing import Any, Optional

import jax
import numpy as np

from pemjax.config import ConfigError

#: exit status of the CLI when another process of a distributed run stopped
PEER_LOST_STATUS = 4
#: default seconds without heartbeats after which the coordination service declares a process dead
HEARTBEAT_TIMEOUT_S = 60


class PeerLost(RuntimeError):
    """Another process of a distributed run stopped (killed, crashed or unreachable)."""


class DistributedError(ConfigError):
    """A distributed run that cannot start (missing or impossible settings, no coordinator)."""


_joined = False


def joined() -> bool:
    """Whether this process has joined a distributed run (``initialize`` succeeded)."""
    return _joined


def _env_int(name: str) -> Optional[int]:
    text = os.environ.get(name)
    if text is None or text == "":
        return None
    try:
        return int(text)
    except ValueError:
        raise DistributedError(f"{name}={text!r} is not an integer; set it to a whole number") from None


def initialize(coordinator: Optional[str] = None, num_processes: Optional[int] = None,
               process_id: Optional[int] = None, heartbeat_timeout: int = HEARTBEAT_TIMEOUT_S,
               init_timeout: int = 300) -> None:
    """Join the distributed run (``jax.distributed.initialize``); call once, before anything else
    touches a device. Arguments left None come from ``JAX_COORDINATOR_ADDRESS``,
    ``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID``, then from cluster auto-detection. Raises
    ``DistributedError`` (one line) for impossible settings or a coordinator that cannot be
    reached within ``init_timeout`` seconds."""
    coordinator = coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS") or None
    num_processes = num_processes if num_processes is not None else _env_int("JAX_NUM_PROCESSES")
    process_id = process_id if process_id is not None else _env_int("JAX_PROCESS_ID")
    if coordinator is not None and (":" not in coordinator or not coordinator.rsplit(":", 1)[1].isdigit()):
        raise DistributedError(f"coordinator address {coordinator!r} is not HOST:PORT (e.g. 10.0.0.1:12355)")
    if num_processes is not None and num_processes < 1:
        raise DistributedError(f"number of processes {num_processes} must be at least 1")
    if process_id is not None and num_processes is not None and not 0 <= process_id < num_processes:
        raise DistributedError(f"process id {process_id} is out of range for {num_processes} processes "
                               f"(ids are 0..{num_processes - 1})")
    if heartbeat_timeout < 1:
        raise DistributedError(f"heartbeat timeout {heartbeat_timeout} s must be at least 1 s")
    global _joined
    try:
        jax.distributed.initialize(coordinator, num_processes, process_id,
                                   initialization_timeout=init_timeout,
                                   heartbeat_timeout_seconds=heartbeat_timeout)
        _joined = True
    except (ValueError, TypeError) as e:   # settings JAX could neither read nor detect
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise DistributedError(f"cannot start the distributed run ({first}); give --coordinator HOST:PORT, "
                               f"--num-processes N and --process-id I (or JAX_COORDINATOR_ADDRESS, "
                               f"JAX_NUM_PROCESSES, JAX_PROCESS_ID)") from None
    except Exception as e:  # the runtime's own errors (unreachable coordinator, timeouts)
        first = str(e).strip().splitlines()[0][:200] if str(e).strip() else type(e).__name__
        raise DistributedError(f"cannot join the distributed run at {coordinator} ({first}); start every "
                               f"process within {init_timeout} s and check the address") from None


def processes() -> int:
    return jax.process_count()


def is_main() -> bool:
    """Process 0: the one that writes the run directory, shows progress and feeds dashboards."""
    return jax.process_index() == 0


#: what the runtime's errors say when the other side of a collective or barrier is gone (gloo's
#: TCP pairs, the coordination service's RPCs and barriers)
_PEER_MARKERS = ("gloo", "connection", "barrier", "deadline_exceeded", "unavailable", "coordination", "heartbeat",
                 "socket closed", "peer")


def _is_peer_failure(e: BaseException) -> bool:
    return isinstance(e, Exception) and any(m in str(e).lower() for m in _PEER_MARKERS)


@contextmanager
def collective(what: str, run_dir=None):
    """Turn a failure of a cross-process step (``what``: a gather, a barrier, a checkpoint) that
    the runtime reports as a lost peer into ``PeerLost``; any other error (a full disk, a bug)
    passes through as it is. A no-op in a single process."""
    if processes() == 1:
        yield
        return
    try:
        yield
    except PeerLost:
        raise
    except Exception as e:
        if not _is_peer_failure(e):
            raise
        first = str(e).strip().splitlines()[0][:160] if str(e).strip() else type(e).__name__
        where = (f"; the newest checkpoint in {run_dir}/checkpoints is intact: resume with `--resume {run_dir}` "
                 f"on all {processes()} processes") if run_dir else ""
        raise PeerLost(f"process {jax.process_index()}: another process of this distributed run stopped during "
                       f"{what} ({first}){where}") from None


def gather(tree: Any) -> Any:
    """Every leaf of ``tree`` (arrays sharded over processes, or local) as a full numpy array on
    every process."""
    if processes() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils
    return multihost_utils.process_allgather(tree, tiled=True)


def to_global(tree: Any, sharding) -> Any:
    """Host values equal on every process, placed as global arrays on ``sharding`` (each process
    supplies its own devices' slices)."""
    def put(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])
    return jax.tree_util.tree_map(put, tree)


def local_first(x) -> np.ndarray:
    """The first run's value of ``x`` (leading run axis) that this process holds: for values every
    run shares (the iteration counter) without a cross-process read."""
    if getattr(x, "is_fully_addressable", True):
        return np.asarray(x)[0]
    return np.asarray(x.addressable_shards[0].data)[0]


def broadcast_text(text: str, limit: int = 4096) -> str:
    """Process 0's ``text`` on every process (a path chosen on process 0)."""
    if processes() == 1:
        return text
    from jax.experimental import multihost_utils
    raw = text.encode()
    if len(raw) > limit:
        raise DistributedError(f"path {text[:60]}... is longer than {limit} bytes; use a shorter --out")
    buf = np.zeros(limit + 4, np.uint8)
    buf[:4] = np.frombuffer(np.uint32(len(raw)).tobytes(), np.uint8)
    buf[4:4 + len(raw)] = np.frombuffer(raw, np.uint8)
    out = np.asarray(multihost_utils.broadcast_one_to_all(buf))
    n = int(np.frombuffer(out[:4].tobytes(), np.uint32)[0])
    return out[4:4 + n].tobytes().decode()


def broadcast_int(value: int) -> int:
    """Process 0's ``value`` on every process."""
    if processes() == 1:
        return int(value)
    from jax.experimental import multihost_utils
    return int(np.asarray(multihost_utils.broadcast_one_to_all(np.int32(value))))


def barrier(name: str) -> None:
    """Wait until every process reaches ``name``."""
    if processes() > 1:
        from jax.experimental import multihost_utils
        multihost_utils.sync_global_devices(name)


class Host:
    """This process's part in a training run, the one place the host loop asks what differs
    between a single process and a distributed run: who writes files (``main``), how a chunk's
    metrics reach the host (``fetch``: a device read, or a gather from every process), and the
    cross-process steps (``collective``, ``broadcast_*``, ``barrier``), no-ops in one process."""

    def __init__(self):
        self.processes = processes()
        self.distributed = self.processes > 1
        self.main = is_main()

    collective = staticmethod(collective)
    gather = staticmethod(gather)
    broadcast_int = staticmethod(broadcast_int)
    broadcast_text = staticmethod(broadcast_text)
    barrier = staticmethod(barrier)

    def fetch(self, metrics: Any, state_iteration, run_dir=None) -> Any:
        """A chunk's metrics as numpy on this host: every run's, in a distributed run too."""
        if not self.distributed:
            return jax.device_get(metrics)
        with collective(f"the metrics up to iteration {int(local_first(state_iteration))}", run_dir):
            return gather(metrics)

