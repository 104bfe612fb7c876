"""Kernels for the serving hot path, and the choice between them by measurement.

``cpu_write`` the fused CPU write; ``dispatch`` which write serves (timed on this machine, per
batch size); ``floor`` the write's physical floor (FLOPs, bytes, FMA peak); ``machine`` what
this CPU is; ``build`` the compile cache. The torch closed form in ``t2mem.memory`` stays the
reference and the training path.
"""
