"""The allocator setting: it takes on glibc, and a process keeps its freed memory."""

from __future__ import annotations

import platform
import subprocess
import sys

import pytest

from stereo.memory import keep_freed_memory

GLIBC = sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc"


@pytest.mark.skipif(not GLIBC, reason="the setting is glibc's")
def test_freed_memory_stays_resident():
    """After freeing a 200 MB heap of 20 MB blocks, the resident size stays
    up with the setting and falls without it (glibc trims the heap)."""
    probe = (
        "import sys, numpy as np\n"
        "from stereo.memory import keep_freed_memory\n"
        "if sys.argv[1] == 'keep': assert keep_freed_memory()\n"
        "def rss():\n"
        "    return int(open('/proc/self/statm').read().split()[1]) * 4096 / 2**20\n"
        "blocks = [np.ones(20 << 18, np.float32) for _ in range(10)]\n"
        "before = rss(); del blocks; print(before - rss())\n"
    )
    given_back = {mode: float(subprocess.run([sys.executable, "-c", probe, mode], capture_output=True, text=True,
                                             check=True).stdout) for mode in ("keep", "default")}
    assert given_back["keep"] < 20, given_back
    assert given_back["default"] > 150, given_back


def test_says_whether_it_took_effect():
    assert keep_freed_memory() is GLIBC
