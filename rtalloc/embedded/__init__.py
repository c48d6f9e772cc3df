"""The embedded allocator: code generation, the C SQP and the generated OSQP workspace."""
