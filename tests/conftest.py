import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")
# One torch thread in each test process and the runs it starts: pytest.ini already runs one worker per core, and a
# second thread per process makes the workers thrash (measured on 2 cores: the velocity-probe test took 208 s beside
# another worker, against 48 s alone; it does not set its own thread count). Set before torch is first imported.
os.environ.setdefault("OMP_NUM_THREADS", "1")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)
