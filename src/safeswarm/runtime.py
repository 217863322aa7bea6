"""Process-level JAX set-up: persistent compilation cache and host device count.

Called once by each entry point (the CLI, the test suite) before any array is made, because XLA
reads its flags only when the backend starts.
"""

from __future__ import annotations

import contextlib
import io
import os
from pathlib import Path


def cache_dir() -> Path:
    root = os.environ.get("SAFESWARM_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "safeswarm"
    )
    return Path(root)


def _machine_tag() -> str:
    """A short fingerprint of this CPU: compiled programs are only reused on the same kind.

    XLA:CPU compiles for the host's instruction set, and JAX's cache key does not say which;
    a cache shared between machines (a home folder on several hosts) would otherwise hand one
    CPU another's code.
    """
    import hashlib
    import platform

    flags = ""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                flags = " ".join(sorted(line.split(":", 1)[1].split()))
                break
    return hashlib.sha256(f"{platform.machine()} {flags}".encode()).hexdigest()[:12]


def usable_cores() -> int:
    """CPU cores this process may run on (its affinity mask; all of them where there is none)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def _mujoco_warnings_to_logging() -> None:
    """MuJoCo (under crazyflow's model building) writes its warnings to MUJOCO_LOG.TXT in the
    working folder, a file in the user's folder on every command; they go to Python's logging
    instead (logger `safeswarm.mujoco`, debug level: the known one is harmless)."""
    import logging

    try:
        import mujoco  # crazyflow's dependency, not ours: without it there is nothing to quiet
    except ImportError:
        return
    log = logging.getLogger("safeswarm.mujoco")
    mujoco.set_mju_user_warning(lambda message: log.debug("%s", message))


def configure_jax(host_devices: int | None = None) -> None:
    """Enable the persistent compilation cache; optionally split the CPU into host devices."""
    if host_devices is not None and host_devices > 1:
        flags = os.environ.get("XLA_FLAGS", "")
        if "xla_force_host_platform_device_count" not in flags:
            os.environ["XLA_FLAGS"] = (
                f"{flags} --xla_force_host_platform_device_count={host_devices}".strip()
            )
    # XLA's C++ log lines (e.g. about cached CPU features) are not for our users.
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    # crazyflow must come before scipy (it sets SCIPY_ARRAY_API); importing it here makes the
    # order right for every entry point. MuJoCo's MJX prints to stdout when its optional Warp
    # back-end is missing; that would corrupt machine-readable output, so it is swallowed.
    with contextlib.redirect_stdout(io.StringIO()):
        import crazyflow  # noqa: F401
    _mujoco_warnings_to_logging()
    import jax

    path = cache_dir() / f"jax-{_machine_tag()}"
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def _count_lines(path: str) -> int | None:
    try:
        with open(path) as f:
            return sum(1 for _ in f)
    except OSError:
        return None


def release_compiled_programs_if_crowded(fraction: float = 0.5) -> bool:
    """Drop this process's compiled XLA programs once its memory mappings near the kernel's limit.

    XLA:CPU maps every compiled kernel into pages of its own, three mappings a kernel: one
    evaluation program of a swarm scenario holds about 3,000. A process that compiles dozens of
    programs (the report suite, the test suite) reaches Linux's per-process limit
    (vm.max_map_count, 65,530 by default) and XLA then segfaults in whatever maps memory next.
    Loops over many programs call this between them; it clears JAX's caches (which are what keep
    the executables alive) only when more than `fraction` of the limit is in use, so programs a
    loop reuses stay compiled in the usual case. Returns whether it cleared.
    """
    used = _count_lines("/proc/self/maps")
    if used is None:  # not Linux: no such limit to guard
        return False
    try:
        limit = int(Path("/proc/sys/vm/max_map_count").read_text())
    except (OSError, ValueError):
        limit = 65530
    if used <= fraction * limit:
        return False
    import gc

    import jax

    jax.clear_caches()
    gc.collect()
    return True


RAY_CONNECT_S = 5.0
"""s: how long a cluster's head may take to accept a connection before --ray-address is refused
(Ray's own client retries for minutes, with no output)."""


def check_answers(address: str) -> None:
    """Refuse at once a `host:port` (or `ray://host:port`) nothing listens on."""
    import socket

    from safeswarm.errors import SafeSwarmError

    if address in ("auto", "local"):
        return
    where = address.split("://", 1)[-1]
    host, sep, port = where.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise SafeSwarmError(f"--ray-address {address}: expected HOST:PORT (or ray://HOST:PORT, or auto)")
    try:
        socket.create_connection((host, int(port)), timeout=RAY_CONNECT_S).close()
    except OSError as e:
        raise SafeSwarmError(f"--ray-address {address}: no Ray cluster answers there ({e.strerror or e})") from None


def start_ray(workers: int, address: str | None):
    """Join the Ray cluster at `address`, or start a local one with `workers` CPUs."""
    import ray

    from safeswarm.errors import SafeSwarmError

    if ray.is_initialized():
        return ray
    import warnings

    # Ray starts its processes with subprocess (fork, then exec at once: no Python runs in the
    # child), which JAX, once imported, warns about as if the child went on with its threads.
    warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
    os.environ.setdefault("RAY_DEDUP_LOGS", "0")
    if address:
        check_answers(address)
    try:
        if address:
            ray.init(address=address, log_to_driver=False, logging_level="ERROR")
        else:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    except (ConnectionError, RuntimeError, ValueError) as e:
        where = address or "a local cluster"
        raise SafeSwarmError(f"--ray-address {where}: could not connect to Ray ({str(e).splitlines()[0]})") from None
    return ray
