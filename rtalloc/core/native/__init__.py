"""The native SQP engine: the C allocator of ``rtalloc/core/csrc`` compiled on first use.

:mod:`.build` compiles it (with the generated OSQP workspace) into a per-user cache;
:mod:`.engine` calls it through ctypes for :class:`rtalloc.core.sqp.SQPAllocator`
(``engine="native"``).
"""

from rtalloc.core.native.build import NativeUnavailableError, cache_dir, library_path

__all__ = ["NativeUnavailableError", "cache_dir", "library_path"]
