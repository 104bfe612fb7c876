"""The paper's latency baselines, built from the policy's own blocks at the same scale.

``framesamp`` (FrameSamp+Modul: sampled past frames re-encoded through a modulation stack),
``memer`` (MemER: a Qwen-VL-shaped high level that selects keyframes, and the policy as its low
level), ``scaling`` (their configs beside each T2Mem config) and ``backbone`` (the policy's
prefix, interface-free sampling path they share). ``loadtest/profile.py`` times them against
T2Mem with the paper's protocol.
"""
