"""A SIGKILLed parent leaves nothing behind (issue #16): the world process deletes its
spec file once read, and when its parent dies it unlinks the parent's shared memory and
temporary report itself, whether it was still starting (importing, compiling), ready
and waiting for t0, or flying (after its grace period, so the amplifier watchdog is
still exercised). Each case runs a real parent (``Rig`` configured and activated in a
child process), kills it with SIGKILL and checks /dev/shm and the temp directory."""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.support import REPO
from tests.support.realtime import process_alive

pytestmark = pytest.mark.rt

PARENT = r"""
import json, sys, threading, time
from hil.core.config import load_config
from hil.rig.rig import Rig
from hil.runtime.flight import load_flight

cfg = load_config(overrides=["executive.preflight_s=0.0", "executive.fifo_priority=0",
                             "executive.mlockall=false", "executive.gc_freeze=false",
                             "vicon.port=0"])
# 200,000 ticks: the world is still flying (20 s) when its parent is killed
rig = Rig(cfg, world="loopback").configure(load_flight("hover"), truth_rows=200_000)
phase = sys.argv[1]
if phase == "starting":  # the world is spawned and still importing / compiling
    threading.Thread(target=rig.activate, daemon=True).start()
    while rig.proc is None:
        time.sleep(0.0005)
else:
    rig.activate()  # the world is ready, waiting for t0
    if phase == "flying":
        rig.start_loop(lambda t0: time.sleep(60))
        rig.wait_started()
        time.sleep(0.2)
print(json.dumps({"pid": rig.proc.pid, "files": list(rig._tmp_files),
                  "shm": [s.name for s in rig.segments] + [rig.endpoint.name]}), flush=True)
time.sleep(120)  # until killed
"""


def _shm_exists(name: str) -> bool:
    return Path(f"/dev/shm/{name.lstrip('/')}").exists()


@pytest.mark.parametrize("phase", ["starting", "ready", "flying"])
def test_a_sigkilled_parent_leaves_no_spec_file_shared_memory_or_report(phase: str) -> None:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    parent = subprocess.Popen([sys.executable, "-c", PARENT, phase], stdout=subprocess.PIPE,
                              env=env, cwd=REPO)
    world_pid = None
    try:
        r, _, _ = select.select([parent.stdout], [], [], 180.0)
        assert r, "the parent did not bring its rig up"
        info = json.loads(parent.stdout.readline())
        world_pid = info["pid"]
        assert info["shm"] and all(_shm_exists(n) for n in info["shm"])
        parent.send_signal(signal.SIGKILL)
        assert parent.wait(10.0) == -signal.SIGKILL
        deadline = time.monotonic() + 30.0  # a world still compiling exits at its next poll
        while process_alive(world_pid) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert not process_alive(world_pid), f"the world outlived its parent ({phase})"
        left = [n for n in info["shm"] if _shm_exists(n)]
        assert left == [], f"shared memory left behind ({phase}): {left}"
        files = [f for f in info["files"] if Path(f).exists()]
        assert files == [], f"temporary files left behind ({phase}): {files}"
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait(10.0)
        if world_pid is not None and process_alive(world_pid):
            os.kill(world_pid, signal.SIGKILL)  # ours, by pid
