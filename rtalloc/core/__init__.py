"""The allocation core: parameters, bounds, the allocation model (eq 10), the allocator contract
and its strategies (closed forms, SQP), and the QP back ends."""
