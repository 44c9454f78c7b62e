"""A CPU budget per service: how many threads its pools get, which cores it may run on, its nice level.

Why: torch's and OpenMP's thread pools wait at a barrier for every thread of a parallel region, so
on a small CPU shared by five services a pool thread that gets descheduled stalls the whole region
(`bench mppi` K=4096: 20 ms on a quiet 2-core machine, 320 ms beside one other niced single-thread
torch process). Every service therefore gets its thread count, and optionally cores and a nice
level, from one table by the machine's core count (DEFAULTS), each overridable in its settings
(`cpu: {threads: 2, cores: [1], nice: 5}`, or `controller.cpu.threads=2` on the command line).

Two places apply it, because libraries read their thread counts at different times:
- the launcher, before a service starts: the thread counts go into the child's environment
  (OpenMP, MKL and OpenBLAS read them when they load, before any service code runs), and the
  affinity and nice level are set on the child as soon as it exists, so its imports run within them;
- the service itself, at start (common.node.run_service; also when it runs alone): affinity,
  nice, torch's intra- and inter-op pools, and (threadpoolctl) the BLAS/OpenMP pools already loaded.
"""
from __future__ import annotations

import logging
import os
import sys
from dataclasses import dataclass
from typing import Any, Mapping, Optional

from pydantic import BaseModel, ConfigDict, Field

log = logging.getLogger("wayfast.cpu")

# Thread-count variables read by the libraries our services load: OpenMP (torch, casadi's solvers),
# MKL, OpenBLAS (numpy), numexpr, and llvmpipe, Mesa's software renderer behind the sim's EGL camera.
THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS",
              "LP_NUM_THREADS")

# Settings that set a service's thread count before the budget existed (perception, controller);
# set explicitly in a profile or on the command line they still count, below `cpu.threads`.
LEGACY_THREAD_FIELDS = ("torch_threads", "cpu_threads")


class CpuBudget(BaseModel):
    """A service's `cpu:` setting; a field left None takes the DEFAULTS entry for this machine."""

    model_config = ConfigDict(extra="forbid")

    threads: Optional[int] = Field(None, ge=1)  # torch / OpenMP / BLAS pool size
    cores: Optional[list[int]] = None  # indices into the CPUs this machine lets us use; None: any of them
    nice: Optional[int] = Field(None, ge=0, le=19)


@dataclass(frozen=True)
class Budget:
    """A resolved budget: what a service process actually gets."""

    threads: int
    cores: Optional[tuple[int, ...]]  # CPU ids (as os.sched_setaffinity takes them); None: any
    nice: int

    def describe(self) -> str:
        cores = "any core" if self.cores is None else f"cores {','.join(map(str, self.cores))}"
        return f"{self.threads} thread{'s' if self.threads != 1 else ''}, {cores}, nice {self.nice}"


def _entry(threads: int, cores: Optional[tuple[int, ...]] = None, nice: int = 0) -> CpuBudget:
    return CpuBudget(threads=threads, cores=None if cores is None else list(cores), nice=nice)


# The default budget of each service by core class (2: up to 3 cores, 4: 4 to 7, 8: eight or more).
# Core entries are indices into the usable CPUs.
# - 2 cores: every service 1 thread, nothing pinned. Alone, TravNet is faster on 2 threads (int8
#   in ONNX Runtime 94 ms a frame against 126 ms on 1, `wayfast bench perception --threads 2|1`,
#   2026-12-16), but beside the sim, estimator and controller the whole stack is what counts:
#   `wayfast bench stack` at rtf 1 gave perception 3.0 maps/s on 1 thread against 2.4 on 2 (float32:
#   2.7 against 2.2), a pool of two on two busy cores waiting at its barriers for a descheduled
#   thread. The controller keeps 1 thread for the same reason (K=4096 MPPI beside TravNet in
#   another process: ~20 ms on 1 thread, 78-117 ms on 2, `bench mppi`'s contended figures).
#   Pinning perception to a core of its own would leave the sim, estimator and controller one core
#   between them. The gateway (the operator's view, not in the robot's loop) yields to everything, and
#   the online learner (services/learner/node.py) to everything and the gateway.
# - 4 cores: perception's 2 threads get cores 2-3 to themselves, the controller core 1, the rest 0-1.
# - 8+ cores: perception 4 threads on 4-7, the controller 2 on 2-3, the rest on 0-1.
DEFAULTS: dict[int, dict[str, CpuBudget]] = {
    2: {"perception": _entry(1), "gateway": _entry(1, nice=10), "learner": _entry(1, nice=19)},
    4: {"perception": _entry(2, (2, 3)), "controller": _entry(1, (1,)), "gateway": _entry(1, (0, 1), nice=10),
        "learner": _entry(1, (0, 1), nice=19)},
    8: {"perception": _entry(4, (4, 5, 6, 7)), "controller": _entry(2, (2, 3)),
        "gateway": _entry(1, (0, 1), nice=10), "learner": _entry(2, (0, 1), nice=10)},
}
# Services without an entry (sim, estimator, router, ros2, tools): one thread, anywhere, or on 0-1.
FALLBACK = {2: _entry(1), 4: _entry(1, (0, 1)), 8: _entry(1, (0, 1))}


def usable_cpus() -> list[int]:
    """The CPU ids this process may run on (a container or cgroup may allow fewer than the machine has)."""
    return sorted(os.sched_getaffinity(0))


def core_class(n_cpus: int) -> int:
    return 8 if n_cpus >= 8 else 4 if n_cpus >= 4 else 2


def default_budget(service: str, n_cpus: int) -> CpuBudget:
    cls = core_class(n_cpus)
    return DEFAULTS[cls].get(service, FALLBACK[cls])


def resolve(service: str, explicit: CpuBudget, legacy_threads: Optional[int] = None,
            cpus: Optional[list[int]] = None) -> Budget:
    """The budget `service` gets on these `cpus`: the explicit setting, then a legacy thread setting,
    then the table. Core indices beyond the usable CPUs wrap around (a 4-core entry on 6 cores)."""
    cpus = usable_cpus() if cpus is None else sorted(cpus)
    table = default_budget(service, len(cpus))
    threads = explicit.threads or legacy_threads or table.threads
    cores = explicit.cores if explicit.cores is not None else table.cores
    nice = explicit.nice if explicit.nice is not None else table.nice
    return Budget(threads=threads, nice=nice,
                  cores=None if cores is None else tuple(sorted({cpus[i % len(cpus)] for i in cores})))


def budget_of(service: str, settings: Any) -> Budget:
    """The budget of a service from its loaded settings (a ServiceSettings)."""
    legacy = next((getattr(settings, f) for f in LEGACY_THREAD_FIELDS if f in settings.model_fields_set), None)
    return resolve(service, settings.cpu, legacy)


def budget_from_profile(service: str, section: Mapping[str, Any]) -> Budget:
    """The budget of a service from its profile section with command-line overrides merged in (what
    the launcher knows before the service has loaded its settings)."""
    legacy = next((section[f] for f in LEGACY_THREAD_FIELDS if section.get(f) is not None), None)
    return resolve(service, CpuBudget.model_validate(section.get("cpu") or {}), legacy)


def thread_env(budget: Budget) -> dict[str, str]:
    """Environment a child needs so that its libraries size their pools by the budget when they load."""
    return {name: str(budget.threads) for name in THREAD_ENV}


def place(pid: int, budget: Budget) -> None:
    """Set affinity and nice level of process `pid` (0: this thread, and the threads it starts later)."""
    if budget.cores is not None:
        os.sched_setaffinity(pid, budget.cores)
    current = os.getpriority(os.PRIO_PROCESS, pid)
    if budget.nice > current:
        os.setpriority(os.PRIO_PROCESS, pid, budget.nice)
    elif budget.nice < current:  # lowering needs privileges; a process started niced stays so
        log.warning("nice %d asked, %d kept (lowering it needs privileges)", budget.nice, current)


def apply(budget: Budget) -> None:
    """Apply a budget to this process: affinity, nice, thread-count environment for libraries still to
    load, and the pools of torch and of the BLAS/OpenMP libraries already loaded."""
    place(0, budget)
    os.environ.update(thread_env(budget))
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=budget.threads)  # numpy's OpenBLAS, torch's libgomp, ... loaded so far
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(budget.threads)
        try:
            torch.set_num_interop_threads(budget.threads)
        except RuntimeError:  # only possible before the first inter-op work; then it keeps its size
            pass
