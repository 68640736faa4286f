"""The reliability checks' shared pieces: the tiny morph problem and the child processes that inject faults (a
SIGKILL at a write point, a process holding a run directory's lock). Used by tests/test_reliability.py and
scripts/reliability_table.py, which must run the very same faults."""

# A tiny problem: 16 cells, 20 steps, 2 control steps, 2 iterations, no logging, one thread (bit-identical reruns).
TINY = ["sim.n_cells=16", "sim.steps=20", "control.stride=10", "logging=quiet", "logging.render_px=64",
        "optim.max_iterations=2", "optim.tol=0", "sim.threads=1"]
# A process that runs mpmtorch-morph and kills itself with SIGKILL at the n-th rename onto a file of a given name:
# the temporary file is written and flushed, the rename never happens (a kill at that write point).
KILL_AT_WRITE = r"""
import os, runpy, signal, sys
name, nth = sys.argv[1], int(sys.argv[2])
real, seen = os.replace, [0]
def replace(src, dst, *a, **k):
    if os.path.basename(os.fspath(dst)) == name:
        seen[0] += 1
        if seen[0] == nth:
            os.kill(os.getpid(), signal.SIGKILL)
    return real(src, dst, *a, **k)
os.replace = replace
sys.argv = ["mpmtorch-morph"] + sys.argv[3:]
runpy.run_module("mpmtorch.app.morph", run_name="__main__")
"""
# A process that takes a run directory's lock and holds it (the other owner in the lock tests).
HOLD_LOCK = r"""
import sys, time
from mpmtorch.app.rundir import RunDirLock
RunDirLock(sys.argv[1]).acquire()
print("locked", flush=True)
time.sleep(300)
"""
