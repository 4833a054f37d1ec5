"""Importing plgslam before torch has torch's OpenMP workers wait passively; a set value wins."""
import os
import subprocess
import sys

SCRIPT = """
import os, sys
if sys.argv[1] == "torch first":
    import torch
import plgslam
from plgslam.host_threads import describe
import torch
print(os.environ.get("OMP_WAIT_POLICY", "unset"))
print(describe())
"""


def _run(order: str, policy: str | None) -> list[str]:
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if policy is not None:
        env["OMP_WAIT_POLICY"] = policy
    r = subprocess.run([sys.executable, "-c", SCRIPT, order], capture_output=True, text=True, env=env, check=True)
    return r.stdout.strip().splitlines()


def test_plgslam_first_sets_passive():
    policy, said = _run("plgslam first", None)
    assert policy == "PASSIVE"
    assert said.startswith("OpenMP workers wait passively")


def test_a_set_value_is_kept():
    policy, said = _run("plgslam first", "ACTIVE")
    assert policy == "ACTIVE"
    assert said == "OpenMP workers: OMP_WAIT_POLICY=ACTIVE as set"


def test_too_late_is_said_not_set():
    policy, said = _run("torch first", None)
    assert policy == "unset"          # setting it now would not reach the loaded runtime
    assert "spin" in said and "import plgslam before torch" in said


def test_slam_logs_it():
    import plgslam
    slam = plgslam.SLAM(overrides=["device=cpu"])
    assert slam.host_threads.startswith("OpenMP workers")
