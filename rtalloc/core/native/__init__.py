"""The native SQP engine: the C allocator of ``rtalloc/core/csrc``, built at install.

:mod:`.engine` loads the extension module that ``setup.py`` builds and drives it for
:class:`rtalloc.core.sqp.SQPAllocator` (``engine="native"``); :mod:`.workspace` generates OSQP's
embedded workspace (at install, and for ``rtalloc codegen``).
"""

from rtalloc.core.native.engine import NativeUnavailableError, available

__all__ = ["NativeUnavailableError", "available"]
