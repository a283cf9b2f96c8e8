"""process_tuning: glibc keeps freed blocks for reuse (no fresh pages per encode); the switch."""

from __future__ import annotations

import os
import resource
import subprocess
import sys

import numpy as np
import pytest

from sgalign_server.process_tuning import keep_freed_memory

glibc_linux = pytest.mark.skipif(not sys.platform.startswith("linux") or not os.confstr("CS_GNU_LIBC_VERSION"),
                                 reason="mallopt tuning applies to glibc on Linux only")


def _minor_faults() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


ROUND = "a = [np.ones(1 << 20, np.float32) for _ in range(6)]; del a\n"  # six 4 MB blocks live at once, as in an encode


def _fresh_pages_per_round(script: str, env: dict[str, str]) -> float:
    """Minor page faults per round of ROUND, 20 rounds after a first one, in a new interpreter."""
    code = (
        "import resource, numpy as np\n" + script + ROUND +
        "f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt\n"
        "for _ in range(20):\n    " + ROUND +
        "print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / 20)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], env={**os.environ, **env}, capture_output=True, text=True, check=True)
    return float(out.stdout.strip())


@glibc_linux
def test_freed_blocks_are_reused_instead_of_mapped_again() -> None:
    tune = "from sgalign_server.process_tuning import keep_freed_memory; assert keep_freed_memory()\n"
    tuned = _fresh_pages_per_round(tune, {})
    # with glibc's defaults the heap top is trimmed past 8 MB free: half the pages come back fresh
    untouched = _fresh_pages_per_round("", {})
    assert untouched > 1000, f"glibc's defaults reused the blocks already ({untouched:.0f} faults per round)"
    assert tuned < 50, f"{tuned:.0f} minor faults per round of six 4 MB blocks after keep_freed_memory()"


@glibc_linux
def test_switched_off_by_environment() -> None:
    code = "from sgalign_server.process_tuning import keep_freed_memory; print(keep_freed_memory())"
    out = subprocess.run([sys.executable, "-c", code], env={**os.environ, "SGALIGN_MALLOC_TUNING": "0"},
                         capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


@glibc_linux
def test_idempotent_in_process() -> None:
    assert keep_freed_memory() and keep_freed_memory()
    a = [np.ones(1 << 20, np.float32) for _ in range(6)]
    del a
    f0 = _minor_faults()
    for _ in range(10):
        a = [np.ones(1 << 20, np.float32) for _ in range(6)]
        del a
    assert (_minor_faults() - f0) / 10 < 50


def _gc_after_settle(env: dict[str, str]) -> tuple[int, int]:
    """(frozen objects, objects a full collection walks) after start-up objects and settle_gc, in
    a new interpreter; then a cycle made after it is still collected."""
    code = (
        "import gc, numpy, sqlalchemy, grpc\n"
        "from sgalign_server.process_tuning import settle_gc\n"
        "settle_gc()\n"
        "class A: pass\n"
        "a = A(); a.me = a; del a\n"
        "assert gc.collect() >= 1  # made after the freeze: collected as usual\n"
        "print(gc.get_freeze_count(), len(gc.get_objects()))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], env={**os.environ, **env}, capture_output=True, text=True,
                         check=True)
    frozen, walked = out.stdout.split()
    return int(frozen), int(walked)


def test_settle_gc_freezes_the_start_up_objects_and_the_switch_turns_it_off() -> None:
    frozen, walked = _gc_after_settle({})
    assert frozen > 20_000 and walked < frozen / 10  # numpy, SQLAlchemy and grpc out of the full passes
    frozen_off, walked_off = _gc_after_settle({"SGALIGN_GC_FREEZE": "0"})
    assert frozen_off == 0 and walked_off > 20_000
