"""uavid3d.allocator: after keep_freed_memory() the per-frame temporaries of a metric reuse the
heap instead of page-faulting on every allocation (counted with getrusage, in fresh processes)."""

import subprocess
import sys

import pytest

CODE = """
import resource, sys
import numpy as np
from uavid3d.allocator import keep_freed_memory
if sys.argv[1] == "tuned":
    assert keep_freed_memory() and keep_freed_memory()  # idempotent
rng = np.random.default_rng(0)
g = rng.uniform(30, 150, 170_000)
p = g * 1.01
def score():  # the shape of metrics._metrics: fresh 1.4 MB temporaries, freed on return
    d = p - g
    r = p / g
    return float(np.mean(np.abs(d) / g)) + float(np.mean(np.log(r) ** 2))
score()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(40):
    score()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults(mode: str) -> int:
    out = subprocess.run([sys.executable, "-c", CODE, mode], capture_output=True, text=True, check=True)
    return int(out.stdout.strip())


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt")
def test_freed_temporaries_are_reused_instead_of_faulted_in():
    default, tuned = _faults("default"), _faults("tuned")
    # 40 calls x 5 temporaries x ~340 pages each fault in with the defaults; tuned, the heap
    # keeps them: at least 20x fewer faults
    assert default > 40 * 340, default
    assert tuned * 20 < default, (tuned, default)
