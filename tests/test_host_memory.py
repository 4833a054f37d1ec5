"""glibc keeps freed host memory for reuse: large CPU tensors stop page-faulting."""
import subprocess
import sys

import pytest

SCRIPT = """
import resource, sys, torch
from plgslam.host_memory import reuse_freed_memory
if sys.argv[1] == "1":
    print(reuse_freed_memory(), file=sys.stderr)
torch.empty(48 << 20, dtype=torch.uint8).fill_(1)   # 48 MiB: above glibc's own mmap threshold
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(60):
    torch.empty(48 << 20, dtype=torch.uint8).fill_(1)
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults(reuse: bool) -> tuple[int, str]:
    r = subprocess.run([sys.executable, "-c", SCRIPT, str(int(reuse))], capture_output=True, text=True, check=True)
    return int(r.stdout.split()[-1]), r.stderr.strip()


def test_reused_memory_does_not_fault_again():
    plain, _ = _faults(False)
    if plain < 60 * (48 << 20) // 4096 // 2:
        pytest.skip(f"this system's allocator already reuses the blocks ({plain} page faults)")
    reused, said = _faults(True)
    if "kept for reuse" not in said:
        pytest.skip(said)
    # measured 86k against 737k: the heap settles after a few blocks (fragmentation), then reuses them
    assert reused < plain // 3, (reused, plain)


def test_slam_says_what_it_did():
    import plgslam
    slam = plgslam.SLAM(overrides=["device=cpu", "reuse_host_memory=false"])
    assert slam.host_memory == "host memory: allocator left as it is"
