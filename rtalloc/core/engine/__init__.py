"""The SQP's engines behind one interface (:class:`~rtalloc.core.engine.base.SQPEngine`).

:mod:`.python_sqp` is the readable reference; the native engine is
:mod:`rtalloc.core.native.engine`. :class:`rtalloc.core.sqp.SQPAllocator` is the facade that
validates the setup, chooses one and delegates every call to it.
"""
