"""Test-session setup: single-threaded BLAS, as the magman command uses (see magman_drake/cli)."""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from magman_drake import visualization  # noqa: E402

# Drake's Meshcat may only be used, and destroyed, on the thread that made it.  A test's Meshcat
# is held by its diagram's reference cycles (pydrake's ref-cycle peers) after the test ends and
# was freed, in one CI run, by a garbage collection that a later test's planner thread happened
# to trigger: the process aborted.  So every Meshcat the tests make (the project makes them all in
# visualization.make_meshcat; the tests and the commands look it up there, the commands at call
# time) is kept here until the session ends, when the main thread frees it.
MESHCATS = []
_make_meshcat = visualization.make_meshcat


def _kept_make_meshcat(*args, **kwargs):
    meshcat = _make_meshcat(*args, **kwargs)
    MESHCATS.append(meshcat)
    return meshcat


visualization.make_meshcat = _kept_make_meshcat
