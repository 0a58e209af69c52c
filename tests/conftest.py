"""Every test starts with the garbage collector's view of a fresh process.

A pytest session accumulates the objects of every test before it (modules, models, scenes), so
a full collection inside a late test scans hundreds of thousands of objects: 100-400 ms was
measured on the 2-core CI machine, enough to fail any test that times its event loop. Freezing
the heap left by earlier tests puts it out of the collector's reach for this test (what the
service does with its start-up heap, :mod:`vista_rt.runtime.heap`); unfreezing afterwards hands
it back. The freeze wraps the whole test protocol, so module- and session-scoped fixtures set
up or torn down with the test are covered too.
"""

from __future__ import annotations

import gc
from collections.abc import Iterator

import pytest


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None) -> Iterator[None]:
    gc.freeze()
    yield
    gc.unfreeze()
