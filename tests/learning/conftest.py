"""The learning tests run on one torch thread (see :func:`tests.learning.synth.one_torch_thread`)."""

from tests.learning.synth import one_torch_thread

__all__ = ["one_torch_thread"]
