"""Fused kernels for the serving hot path (the torch closed form in ``t2mem.memory`` stays the
reference and the training path)."""
