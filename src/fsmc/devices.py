"""Host devices: let JAX run one device per usable CPU core.

XLA:CPU runs one device's per-sample kernels on one core at a time (its thread pool spreads
small kernels without gain), so `fsmc.sweep` and `fsmc.tune` use several cores by sharding
their batches over several host devices. `use_all_cpu_cores` asks for one host device per core
the process may run on; call it before JAX starts its backends (before the first
computation), as the command line and the notebooks do. It also gives XLA's intra-op pool a
single thread (``NPROC=1``, unless set): the parallelism comes from the devices (measured
throughput is the same or higher), and jaxlib 0.10.2's batched LAPACK kernels can deadlock a
pool whose every thread waits on it (README "Known issues").

Example:
    >>> import fsmc
    >>> fsmc.use_all_cpu_cores()      # first thing in a notebook
"""

from __future__ import annotations

import os


def usable_cores() -> int:
    """The CPU cores this process may run on (its affinity, not the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not on Linux
        return os.cpu_count() or 1


def use_all_cpu_cores() -> int:
    """Ask for one JAX host device per usable core (no change if ``XLA_FLAGS`` already sets a
    device count, or once JAX's backends have started); returns the device count asked for.
    Sets ``NPROC=1`` (one intra-op thread) unless ``NPROC`` is already set."""
    os.environ.setdefault("NPROC", "1")
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" in flags:
        return int(flags.split("xla_force_host_platform_device_count=")[1].split()[0])
    cores = usable_cores()
    if cores > 1:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={cores}".strip()
    return cores


def use_compile_cache(folder) -> str:
    """Keep every compiled program in ``folder`` (JAX's persistent compilation cache), so that
    a later process with the same programs reads them back instead of compiling them again:
    a study run again with other gain values, plant parameters of the same kind or another
    seed (traced arguments) compiles nothing it compiled before; other shapes (horizon,
    ensemble, number of axes, real-axis dynamics) compile their programs once more. Call it
    before the first computation; the folder (``~`` expanded) is created if missing. Returns
    its absolute path.

    Entries are keyed by the program, the jaxlib version and the compiler flags, so a stale
    entry is never used, only missed. Write entries with one XLA intra-op thread (``NPROC=1``,
    as `use_all_cpu_cores` sets), the setting under which writing them has been seen safe on
    jaxlib 0.10.2 (README "Known issues"); fsmc's commands do (``--compile-cache DIR`` or
    ``FSMC_COMPILE_CACHE``; not ``fsmc bench``, which times compilation).
    """
    import jax

    path = os.path.abspath(os.path.expanduser(os.fspath(folder)))
    if os.path.exists(path) and not os.path.isdir(path):
        raise ValueError(f"compile cache {folder!r} is not a folder")
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as err:
        raise ValueError(f"compile cache {folder!r} cannot be created: {err.strerror}") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise ValueError(f"compile cache {folder!r} is not writable")
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path
