"""Simulations as Ray actors: the worker processes of :class:`~mrmel_sb3.ecodriving.vec_env.EcoDrivingVecEnv`
placed anywhere in a Ray cluster (``EcoDrivingVecEnv(..., backend="ray")``).

Each simulation lives in one actor (libsumo holds one simulation per process, so an actor cannot host
several), and the env talks to it through two small adapters with the interface of what it uses for a
local worker: :class:`RayRemote` is the pipe (``send`` / ``poll`` / ``recv``) and :class:`RayProcess` the
process (``is_alive`` / ``kill`` / ``join`` / ``pid``). So everything above the transport, fault
recovery included, is the code the local workers run:

- one command is one actor call (a step is one round trip per simulation); the reply holds the
  ``("starting", scenario)`` notices the host emitted while serving it, then the reply itself;
- a dead actor (killed, its node lost, SUMO crashing the process) shows as a dead process: the env
  logs the fault, starts a new actor restored to the sampler state of the last episode start, and
  excludes a scenario after repeated failures, as for a local worker;
- observations travel packed (occupied slots only), as they do through the local pipes.

The scenario set is put into Ray's object store once and shared by every actor of the env.
"""

from __future__ import annotations

import collections
import contextlib
import os
import socket
from typing import Any

from mrmel_sb3.ecodriving.host import SimulationHost

__all__ = ["BACKENDS", "RayProcess", "RayRemote", "check_ray_address", "init_ray", "spawn_actor"]

#: where simulations and evaluation episodes run: worker processes on this machine, or Ray in a cluster
BACKENDS = ("local", "ray")

#: seconds the TCP probe of a Ray address waits (Ray itself retries an unreachable GCS for minutes)
PROBE_TIMEOUT = 5.0


def check_ray_address(address: str, timeout: float = PROBE_TIMEOUT) -> None:
    """Fail fast when nothing listens at a Ray address.

    ``ray.init`` retries an unreachable GCS for minutes, logging "Failed to connect to GCS" every few
    seconds; one TCP connection with a short timeout tells a wrong address at once. ``"auto"`` is left to
    Ray, which finds the cluster of this machine or says at once that there is none.

    :param address: ``"host:port"`` (a head node's GCS) or ``"ray://host:port"`` (a Ray client server)
    :param timeout: seconds to wait for the connection
    :raises RuntimeError: nothing accepts connections at the address, or the address has no port
    """
    if address == "auto":
        return
    target = address.removeprefix("ray://")
    host, sep, port = target.rpartition(":")
    if not sep or not port.isdigit():
        raise RuntimeError(f"Ray address {address!r} has no port: give HOST:6379, ray://HOST:10001 or auto")
    host = host.strip("[]") or "127.0.0.1"  # [::1]:6379 is an IPv6 address
    try:
        with socket.create_connection((host, int(port)), timeout=timeout):
            pass
    except OSError as error:
        if isinstance(error, TimeoutError):
            reason = f"no answer within {timeout:g} s"
        else:
            reason = (error.strerror or type(error).__name__).lower()
        raise RuntimeError(
            f"cannot reach a Ray cluster at {address} ({reason}): "
            "start one with `ray start --head` or fix --ray-address"
        ) from None


def init_ray(address: str | None, num_cpus: int | None = None) -> bool:
    """Connect to Ray unless this process already is.

    :param address: ``None`` starts a local instance bound to 127.0.0.1 (nothing listens beyond this
        machine); ``"auto"`` joins the cluster this machine belongs to; ``"ray://host:10001"`` connects a
        client; ``"host:6379"`` joins a head node
    :param num_cpus: CPUs of a local instance (default: this machine's)
    :return: whether this call started the connection (the caller then shuts it down)
    """
    # No usage reporting to the outside world from a research cluster (and none is reachable here).
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    try:
        import ray
    except ImportError:
        raise ImportError("the Ray backend needs Ray: pip install 'mrmel-sb3[ray]'") from None
    if ray.is_initialized():
        return False
    if address is None:
        ray.init(
            include_dashboard=False,
            num_cpus=num_cpus or os.cpu_count(),
            log_to_driver=False,
            _node_ip_address="127.0.0.1",
        )
    else:
        check_ray_address(address)
        try:
            ray.init(address=address, log_to_driver=False)
        except ConnectionError as error:  # "auto" without a cluster on this machine
            raise RuntimeError(f"cannot connect to Ray at {address}: {error}") from None
    return True


class _SimActor:
    """The actor: a :class:`~mrmel_sb3.ecodriving.host.SimulationHost` answering one command per call."""

    def __init__(self, kwargs: list[dict[str, Any]], k: int) -> None:
        self.notices: list[tuple[str, Any]] = []
        self.host = SimulationHost(kwargs[k], self.notices.append)

    def handle(self, cmd: str, data: Any) -> list[tuple[str, Any]]:
        """The notices emitted while serving the command, then its reply."""
        self.notices.clear()
        if cmd == "close":
            self.host.close()
            reply: tuple[str, Any] = ("ok", None)
        else:
            reply = self.host.handle(cmd, data)
        return [*self.notices, reply]

    def pid(self) -> int:
        return os.getpid()


def spawn_actor(kwargs_ref: Any, k: int, num_cpus: float = 1.0) -> tuple[RayRemote, RayProcess]:
    """Start the actor of simulation ``k``.

    :param kwargs_ref: the :class:`SlotSimulation` arguments of every simulation, as a Ray object reference
    :param k: simulation index
    :param num_cpus: CPUs the actor reserves (SUMO is single-threaded)
    :return: its pipe and process adapters
    """
    import ray

    # max_restarts=0: the env restarts a dead simulation itself, on the next scenario of its sequence
    actor = ray.remote(num_cpus=num_cpus, max_restarts=0)(_SimActor).remote(kwargs_ref, k)
    process = RayProcess(actor)
    return RayRemote(actor, process), process


class RayProcess:
    """What the env reads of a worker process, for an actor.

    :param actor: the actor handle
    """

    def __init__(self, actor: Any) -> None:
        self.actor = actor
        self.death: str | None = None  # why it died, once it did
        self._pid: int | None = None

    @property
    def pid(self) -> int | None:
        """The actor's process id on its node (``None`` once it is gone)."""
        if self._pid is None and self.death is None:
            import ray

            try:
                self._pid = int(ray.get(self.actor.pid.remote(), timeout=120))
            except Exception as error:  # an actor that cannot answer is dead
                self.died(f"Ray actor died: {type(error).__name__}: {error}")
        return self._pid

    def died(self, reason: str) -> None:
        if self.death is None:
            self.death = reason

    def is_alive(self) -> bool:
        return self.death is None

    def kill(self) -> None:
        """Kill the actor (the env's answer to a timeout, and the ``"kill"`` fault drill)."""
        import ray

        with contextlib.suppress(Exception):  # already gone
            ray.kill(self.actor, no_restart=True)
        self.died(f"Ray actor (pid {self._pid}) was killed")

    def join(self, timeout: float | None = None) -> None:
        """Nothing to wait for: Ray reaps its actors."""

    terminate = kill

    @property
    def exitcode(self) -> int | None:
        return None if self.death is None else 1


class RayRemote:
    """A pipe to an actor: ``send`` starts a call, ``poll`` / ``recv`` read its messages in order.

    :param actor: the actor handle
    :param process: the adapter told of the actor's death
    """

    def __init__(self, actor: Any, process: RayProcess) -> None:
        self.actor = actor
        self.process = process
        self.pending: collections.deque[Any] = collections.deque()  # object refs of calls not yet read
        self.messages: collections.deque[tuple[str, Any]] = collections.deque()

    def send(self, message: tuple[str, Any]) -> None:
        if not self.process.is_alive():
            raise BrokenPipeError(self.process.death)
        cmd, data = message
        self.pending.append(self.actor.handle.remote(cmd, data))

    def poll(self, timeout: float | None = 0.0) -> bool:
        """Whether a message is ready (waiting up to ``timeout`` s for the oldest call's reply)."""
        if self.messages:
            return True
        if not self.pending:
            return False
        import ray

        try:  # one call into Ray per reply (ray.wait then ray.get cost twice the round trip)
            self.messages.extend(ray.get(self.pending[0], timeout=timeout))
        except ray.exceptions.GetTimeoutError:
            return False
        except Exception as error:  # RayActorError (killed, node lost) or the actor's process crashing
            self.pending.clear()
            self.process.died(f"Ray actor died: {type(error).__name__}: {str(error).splitlines()[0]}")
            return False
        self.pending.popleft()
        return True

    def recv(self) -> tuple[str, Any]:
        if not self.messages and not self.poll(None):
            raise EOFError(self.process.death or "Ray actor gave no reply")
        return self.messages.popleft()

    def close(self) -> None:
        self.pending.clear()
