"""Test-session setup: single-threaded BLAS, as the magman command uses (see magman_drake/cli)."""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
