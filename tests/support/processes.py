"""Process clean-up shared by the tests that start programs."""

import os
import signal
import subprocess


def kill_groups(processes) -> None:
    """SIGKILL the process group of every still-running ``Popen`` and reap it (bounded)."""
    for p in processes:
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        try:
            p.wait(5)
        except subprocess.TimeoutExpired:
            pass
