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
