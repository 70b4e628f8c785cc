"""mavguard: a MAVLink middleware that guards the desired trajectory (see README.md)."""

import os as _os

# The guard's matrices are small (tens of states) and its loops single-threaded: a BLAS
# thread pool only spins beside them, taking the CPU the forwarding loop, the vehicle and
# the other processes of a 2-core companion need (on this project's 2-core machines it
# made a replay 1.5x slower, the read phase, which does no BLAS, included).  So one BLAS
# thread, unless the user chose otherwise; it takes effect when numpy loads its BLAS, i.e.
# when mavguard is imported first (the commands are).
_os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
