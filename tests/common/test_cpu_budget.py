"""CPU budgets (common.cpu): the default table by core count, overrides, and what a service process gets."""
import json
import os
import subprocess
import sys

import pytest

from common import cpu
from common.config import ServiceSettings, load_settings
from services.controller.settings import ControllerSettings
from services.perception.settings import PerceptionSettings

SERVICES = ["router", "sim", "estimator", "perception", "controller", "gateway"]


@pytest.mark.parametrize("n_cpus", [2, 3, 4, 6, 8, 16])
def test_defaults_give_every_service_threads_within_the_machine(n_cpus):
    cpus = list(range(n_cpus))
    budgets = {s: cpu.resolve(s, cpu.CpuBudget(), cpus=cpus) for s in SERVICES}
    for b in budgets.values():
        assert 1 <= b.threads <= n_cpus
        assert b.cores is None or (set(b.cores) <= set(cpus) and len(b.cores) >= 1)
    if n_cpus < 4:  # two cores: none pinned, one thread each (a pool of two waits on busy cores)
        assert all(b.cores is None and b.threads == 1 for b in budgets.values())
    else:  # perception's pool has cores that no other service's budget includes
        others = {c for s, b in budgets.items() if s != "perception" for c in b.cores}
        assert len(budgets["perception"].cores) == budgets["perception"].threads
        assert not set(budgets["perception"].cores) & others
    assert budgets["gateway"].nice > budgets["controller"].nice  # the operator's view yields to control


def test_core_indices_map_onto_the_usable_cpus():
    # a cgroup that allows CPUs 4-7 only: the 4-core entry's indices 2-3 are CPUs 6-7
    assert cpu.resolve("perception", cpu.CpuBudget(), cpus=[4, 5, 6, 7]).cores == (6, 7)


def test_explicit_budget_then_legacy_thread_settings_then_the_table():
    cpus = [0, 1]
    assert cpu.budget_of("controller", ControllerSettings()).threads == cpu.resolve("controller", cpu.CpuBudget()).threads
    assert cpu.budget_of("controller", ControllerSettings(cpu_threads=2)).threads == 2  # the old name still works
    settings = PerceptionSettings(torch_threads=2, cpu={"threads": 3, "cores": [1], "nice": 4})
    b = cpu.budget_of("perception", settings)
    assert (b.threads, b.nice) == (3, 4) and len(b.cores) == 1
    assert cpu.budget_from_profile("perception", {"torch_threads": 2}).threads == 2
    assert cpu.resolve("sim", cpu.CpuBudget(nice=7), cpus=cpus) == cpu.Budget(threads=1, cores=None, nice=7)


def test_budget_is_a_setting_of_every_service(tmp_path):
    profile = tmp_path / "p.yaml"
    profile.write_text("cpu: {nice: 2}\nestimator: {cpu: {threads: 2}}\n")
    s = load_settings(ServiceSettings, "estimator", profile, ["cpu.cores=[0]"])
    assert s.cpu == cpu.CpuBudget(threads=2, cores=[0], nice=2)  # top level, section, command line merged
    with pytest.raises(ValueError):
        ServiceSettings(cpu={"thread": 2})  # a typo fails loudly


def test_thread_env_names_every_pool_library():
    env = cpu.thread_env(cpu.Budget(threads=3, cores=None, nice=0))
    assert env["OMP_NUM_THREADS"] == env["OPENBLAS_NUM_THREADS"] == env["MKL_NUM_THREADS"] == "3"


APPLY = """
import json, os, sys, torch
from common import cpu
cpu.apply(cpu.Budget(threads=int(sys.argv[1]), cores=(int(sys.argv[2]),), nice=int(sys.argv[3])))
print(json.dumps({"torch": torch.get_num_threads(), "affinity": sorted(os.sched_getaffinity(0)),
                  "nice": os.getpriority(os.PRIO_PROCESS, 0), "omp": os.environ["OMP_NUM_THREADS"]}))
"""


def test_apply_sets_torch_threads_affinity_and_nice_in_the_process():
    core = max(os.sched_getaffinity(0))
    nice = os.getpriority(os.PRIO_PROCESS, 0) + 1
    out = subprocess.run([sys.executable, "-c", APPLY, "1", str(core), str(nice)], capture_output=True, text=True,
                         timeout=120, check=True)
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got == {"torch": 1, "affinity": [core], "nice": nice, "omp": "1"}
