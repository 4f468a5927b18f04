"""The test tiers: ``python -m pytest`` is the fast tier, ``pytest -m slow -n 0`` the rest.

The fast tier must finish in a few minutes on a fresh machine, whose compile cache
(``$OBSANALYSIS_CACHE``, ``~/.cache/obsanalysis``) is empty. Besides the tests marked
``@pytest.mark.slow`` in their modules (benchmark harness, full 300 s fish runs, seed
ensembles), the tests below are slow only there: each builds a fish NMPC whose C library
(``-O2 -march=native``, one per metric) takes 25 s to several minutes to compile on a
shared 2-core machine before the test proper runs (measured with an empty cache: 343 s,
128 s and 88 s for the first three). They are marked slow here, in one place, rather
than in modules other work is changing; a name that no longer exists in a collected
module is an error, so the list cannot silently go stale.
"""

from __future__ import annotations

import pytest

COMPILES_FISH_LIBRARIES = (
    "tests/test_nmpc_fish.py::test_fish_stagewise_ipopt_has_the_exact_hessian",
    "tests/test_nmpc_fish.py::test_fish_fatrop_on_stages_agrees_with_ipopt",
    "tests/test_nmpc_fish.py::test_fish_fatrop_on_stages_that_never_returns_is_killed_and_goes_to_ipopt",
    "tests/test_fish_closed_loop.py::test_cli_writes_the_npz_contract",
    # the module fixture short_run: a 12 s fish closed loop
    "tests/test_fish_closed_loop.py::test_inputs_obey_bounds_and_rate_bounds",
    "tests/test_fish_closed_loop.py::test_supervisor_keeps_the_glide_consistent",
    "tests/test_fish_closed_loop.py::test_short_run_is_sane",
    "tests/test_fish_closed_loop.py::test_same_seed_same_run",
    # a 6 s fish closed loop near the target (the turn commitment)
    "tests/test_fish_closed_loop.py::test_tail_keeps_its_side_near_the_target",
)


@pytest.hookimpl(tryfirst=True)  # before -m deselects by marker
def pytest_collection_modifyitems(config, items):
    by_id = {}
    for item in items:
        by_id.setdefault(item.nodeid.split("[")[0], []).append(item)
    collected = {item.nodeid.split("::")[0] for item in items}
    stale = []
    for nodeid in COMPILES_FISH_LIBRARIES:
        if nodeid in by_id:
            for item in by_id[nodeid]:
                item.add_marker(pytest.mark.slow)
        elif nodeid.split("::")[0] in collected and not config.getoption("keyword"):
            stale.append(nodeid)
    if stale:
        raise pytest.UsageError("tests/conftest.py lists tests that do not exist: "
                                + ", ".join(stale))
    items.sort(key=_module_rank)  # stable: the order inside a module is kept


# The modules that take longest in the fast tier (report renders, closed loops,
# cross-checks, subprocesses), longest first as measured with an empty cache (9-35 s of
# test time each, 2026-12-24). With --dist loadfile a module runs whole on one worker, so
# these go first (pyproject.toml's --no-loadscope-reorder keeps this order): started
# last, one of them would leave the other worker idle at the end.
LONGEST_FIRST = ("test_adversarial.py", "test_crosscheck.py", "test_report_caches.py",
                 "test_file_models.py", "test_report.py", "test_compiled_step.py",
                 "test_architecture.py", "test_derive_cli.py", "test_adversarial_derive.py",
                 "test_notebooks.py", "test_vehicle_control.py", "test_estimators.py",
                 "test_figure_exports.py", "test_report_ensemble.py",
                 "test_identifiability.py", "test_estimate.py")


def _module_rank(item) -> int:
    name = item.nodeid.split("::")[0].rsplit("/", 1)[-1]
    return LONGEST_FIRST.index(name) if name in LONGEST_FIRST else len(LONGEST_FIRST)
