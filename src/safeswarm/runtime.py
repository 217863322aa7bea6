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
    import jax

    path = cache_dir() / f"jax-{_machine_tag()}"
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
