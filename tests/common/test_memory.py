"""common/memory.py: glibc's malloc settings and trim (mallopt(3), malloc_trim(3)); each case runs in
a fresh interpreter, as a service's settings apply to its whole process."""
import json
import subprocess
import sys

import pytest

from common import memory

# Camera-frame-sized blocks drawn between small ones that stay alive, as the sim's frames are between
# its messages: how much of the blocks' memory is still resident after they are all freed.
HELD_AFTER_FREE = r"""
import json, sys
from common.memory import steady_heap
if sys.argv[1] == "steady":
    steady_heap()
def rss_mb():
    for line in open("/proc/self/status"):
        if line.startswith("RssAnon"):
            return int(line.split()[1]) / 1024
big, small = [], []
first = bytearray(400_000); del first  # glibc's threshold rises to the largest mapped block freed
before = rss_mb()
for i in range(200):
    big.append(bytearray(400_000))
    small.append(bytes(i % 250 + 1) * 50)
grown = rss_mb() - before
big.clear()
print(json.dumps({"grown": grown, "held": rss_mb() - before}))
"""


def held_after_free(mode: str) -> dict:
    out = subprocess.run([sys.executable, "-c", HELD_AFTER_FREE, mode], capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


@pytest.mark.skipif(getattr(memory._libc(), "mallopt", None) is None, reason="the C library has no mallopt (not glibc)")
def test_a_steady_heap_gives_back_big_blocks_as_they_are_freed():
    default, steady = held_after_free("default"), held_after_free("steady")
    assert default["grown"] > 60 and steady["grown"] > 60, (default, steady)  # 80 MB of blocks were resident
    assert default["held"] > 40, default  # glibc's default keeps them in the heap, pinned by the small ones
    assert steady["held"] < 10, steady  # mapped on their own, each unmapped when freed
