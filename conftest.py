"""The test configuration shared by both halves of ``make test`` (``tests/`` and the notebooks
under nbval): one thread per test worker, ``pytest -n auto`` as many workers as the CPUs this
process may use (``cape_lite.config.worker_count``, ``$CAPE_LITE_WORKERS`` overrides), and each
notebook's cells kept together on one worker, in order."""
import pytest

from cape_lite.config import apply_thread_policy, worker_count

# before any test imports numpy's or torch's pools into use; exported, so the notebook kernels,
# torchrun workers and served apps the tests start inherit one thread too
apply_thread_policy("worker")


def pytest_xdist_auto_num_workers(config):
    return worker_count()


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    # --dist loadgroup sends a group to one worker in collection order: a notebook's cells share
    # one kernel and must run there in order; every other test is scheduled on its own
    for item in items:
        if item.nodeid.split("::", 1)[0].endswith(".ipynb"):
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::", 1)[0]))
    # the long tests (trainings, torchrun, browsers, the body build: marked slow or browser) first,
    # in collection order among themselves, so that none of them starts last and leaves the other
    # worker idle at the end; a stable sort keeps each module's tests together otherwise
    items.sort(key=lambda it: 0 if (it.get_closest_marker("slow") or it.get_closest_marker("browser")) else 1)
