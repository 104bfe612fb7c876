"""The fused CPU write against the torch closed form and the float64 per-head reference.

These run the real compiled kernel: on a machine without a C compiler ``test_builds_here``
fails rather than the rest being skipped.
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys

import pytest
import torch
import torch.nn.functional as F

from t2mem import memory
from t2mem.kernels import cpu_write
from t2mem.kernels.machine import cpu_info
from t2mem.memory import FastState, WriteStats
from t2mem.memory_test import reference_write

# heads, d, h: "reference_head" has the reference head (its K = 256 products are split in two
# L1-sized panels); "narrow" a hidden width below 2 d.
SIZES = {"small": (2, 16, 32), "tiny": (4, 32, 128), "reference_head": (2, 64, 256), "narrow": (2, 64, 16)}
TOKENS = 16


def make_layers(layers=3, batch=3, size="small", seed=0, drift=0.05, tokens=TOKENS):
    """Drifted FP32 states, their W0 (non-zero biases), bindings and per-layer rho."""
    heads, d, h = SIZES[size]
    gen = torch.Generator().manual_seed(seed)
    inits, states, ks, vs, rhos = [], [], [], [], []
    for _ in range(layers):
        w0 = memory.init_state(heads, d, h, std=0.3, generator=gen)
        w0 = FastState(
            w0.w1,
            0.1 * torch.randn(w0.b1.shape, generator=gen),
            w0.w2,
            0.1 * torch.randn(w0.b2.shape, generator=gen),
        )
        inits.append(w0)
        states.append(
            memory.expand_state(w0, batch).map(lambda t: t.add_(drift * torch.randn(t.shape, generator=gen)))
        )
        ks.append(torch.randn(batch, heads, tokens, d, generator=gen))
        vs.append(torch.randn(batch, heads, tokens, d, generator=gen))
        rhos.append(torch.tensor(math.log(math.e - 1.0) + 0.3 * len(rhos)))
    return states, inits, ks, vs, rhos


def multipliers(rhos):
    return torch.stack([0.5 * F.softplus(r) for r in rhos])


def clone(states):
    return [s.map(torch.clone) for s in states]


def torch_writes(states, inits, ks, vs, rhos, **kw):
    out = clone(states)
    stats = [memory.write(s, w0, k, v, r, out=s, **kw)[1] for s, w0, k, v, r in zip(out, inits, ks, vs, rhos)]
    return out, stats


def fused_writes(states, inits, ks, vs, rhos, **kw):
    out = clone(states)
    stats = cpu_write.write_layers(out, inits, ks, vs, multipliers(rhos), **kw)
    return out, stats


# Forced builds: both vector widths (the compiler lowers 16 lanes to register pairs where the
# CPU has no AVX-512: slow, but the same arithmetic), and K panels blocked for a 4 KiB L1 (every
# product of the reference head split in 8 or more panels, accumulated).
VARIANTS = {
    "8 lanes": {"lanes": 8},
    "16 lanes": {"lanes": 16},
    "8 lanes, 4 KiB L1": {"lanes": 8, "l1_bytes": 4096},
    "16 lanes, 4 KiB L1": {"lanes": 16, "l1_bytes": 4096},
}


def assert_update_close(got, want, before, rtol):
    """The change each write made agrees, relative to the largest change of the field."""
    for name, g, w, b in zip(FastState._fields, got, want, before):
        scale = (w - b).abs().max().clamp_min(1e-12)
        err = ((g - b) - (w - b)).abs().max() / scale
        assert err < rtol, f"{name}: update differs by {err:.2e} of its size"


def test_builds_here():
    assert shutil.which(os.environ.get("CC") or "cc"), "no C compiler: the fused write cannot be built"
    assert cpu_write.available(), cpu_write.unavailable_reason()
    assert cpu_write.unavailable_reason() is None


def test_native_build_has_the_machine_vector_width():
    """16 lanes where the CPU has AVX-512F, 8 elsewhere; the info names the caches it read."""
    kernel = cpu_write.native()
    want = 16 if cpu_info().isa == "avx512f" else 8
    assert kernel.lanes == want and kernel.info.startswith(f"{want} lanes")
    l1 = cpu_info().l1d_bytes
    if l1:
        assert f"L1 {l1 // 1024} KiB" in kernel.info


@pytest.mark.parametrize("variant", list(VARIANTS))
@pytest.mark.parametrize(("size", "batch", "tokens"), [("reference_head", 2, 16), ("narrow", 1, 32)])
@torch.no_grad()
def test_every_variant_matches_the_references(variant, size, batch, tokens):
    """Each forced build (vector width, L1 blocking) against the float64 per-head reference and
    the torch closed form, stats included."""
    kernel = cpu_write.build(**VARIANTS[variant])
    assert kernel.lanes == VARIANTS[variant]["lanes"]
    states, inits, ks, vs, rhos = make_layers(layers=2, batch=batch, size=size, tokens=tokens)
    got = clone(states)
    got_stats = kernel.write_layers(got, inits, ks, vs, multipliers(rhos))
    want, want_stats = torch_writes(states, inits, ks, vs, rhos)
    for layer in range(2):
        f64 = [s.map(torch.Tensor.double) for s in (states[layer], inits[layer])]
        ref_state, ref = reference_write(*f64, ks[layer].double(), vs[layer].double(), rhos[layer].double())
        assert_update_close([t.double() for t in got[layer]], ref_state, f64[0], 1e-4)
        assert_update_close(got[layer], want[layer], states[layer], 1e-4)
        for name in ("loss", "grad_sq", "curvature", "q", "b", "ell", "eta", "beta"):
            a = getattr(got_stats[layer], name).double()
            torch.testing.assert_close(a, ref[name], rtol=2e-4, atol=1e-7, msg=f"{variant} {layer} {name}")
        for name in WriteStats._fields:
            a, b = getattr(got_stats[layer], name), getattr(want_stats[layer], name)
            torch.testing.assert_close(a, b, rtol=2e-4, atol=1e-6, msg=f"{variant} {layer} {name}")


def test_bad_variants_are_refused():
    with pytest.raises(ValueError, match="lanes: expected 8, 16"):
        cpu_write.build(lanes=4)
    with pytest.raises(ValueError, match="l1_bytes: expected at least 1024"):
        cpu_write.build(l1_bytes=64)


@pytest.mark.parametrize("size", ["small", "tiny"])
@pytest.mark.parametrize("adaptive", [True, False])
@torch.no_grad()
def test_matches_torch_closed_form(size, adaptive):
    states, inits, ks, vs, rhos = make_layers(size=size)
    want, want_stats = torch_writes(states, inits, ks, vs, rhos, adaptive=adaptive)
    got, got_stats = fused_writes(states, inits, ks, vs, rhos, adaptive=adaptive)
    for layer in range(len(states)):
        assert_update_close(got[layer], want[layer], states[layer], 1e-4)
        for name in WriteStats._fields:
            a, b = getattr(got_stats[layer], name), getattr(want_stats[layer], name)
            assert a.shape == b.shape == (3, SIZES[size][0]), name
            torch.testing.assert_close(a, b, rtol=2e-4, atol=1e-6, msg=f"layer {layer} {name}")


@pytest.mark.parametrize(
    ("size", "batch", "tokens"), [("reference_head", 1, 16), ("narrow", 2, 32), ("small", 1, 48)]
)
@torch.no_grad()
def test_matches_torch_closed_form_at_other_shapes(size, batch, tokens):
    states, inits, ks, vs, rhos = make_layers(layers=2, batch=batch, size=size, tokens=tokens)
    want, want_stats = torch_writes(states, inits, ks, vs, rhos)
    got, got_stats = fused_writes(states, inits, ks, vs, rhos)
    for layer in range(2):
        assert_update_close(got[layer], want[layer], states[layer], 1e-4)
        for name in WriteStats._fields:
            a, b = getattr(got_stats[layer], name), getattr(want_stats[layer], name)
            torch.testing.assert_close(a, b, rtol=2e-4, atol=1e-6, msg=f"{size} layer {layer} {name}")


@torch.no_grad()
def test_beta_one_control_with_a_mask():
    states, inits, ks, vs, rhos = make_layers()
    mask = torch.tensor([False, True, True])
    want, want_stats = torch_writes(states, inits, ks, vs, rhos, adaptive=False, mask=mask)
    got, got_stats = fused_writes(states, inits, ks, vs, rhos, adaptive=False, mask=mask)
    for layer in range(len(states)):
        assert all(torch.equal(g[0], b[0]) for g, b in zip(got[layer], states[layer]))
        assert_update_close(got[layer], want[layer], states[layer], 1e-4)
        assert torch.all(got_stats[layer].beta == 1.0)
        torch.testing.assert_close(got_stats[layer].step, want_stats[layer].step, rtol=2e-4, atol=1e-9)


@torch.no_grad()
def test_inputs_of_other_dtypes_and_layouts_are_converted():
    states, inits, ks, vs, rhos = make_layers()
    want, want_stats = fused_writes(states, inits, ks, vs, rhos)
    strided = [k.double().transpose(-1, -2).contiguous().transpose(-1, -2) for k in ks]
    got, got_stats = fused_writes(states, inits, strided, [v.double() for v in vs], rhos)
    for a, b in zip(got + [tuple(got_stats[0])], want + [tuple(want_stats[0])]):
        assert all(torch.equal(x, y) for x, y in zip(a, b))


@torch.no_grad()
def test_matches_float64_reference():
    states, inits, ks, vs, rhos = make_layers(layers=2, batch=2)
    got, got_stats = fused_writes(states, inits, ks, vs, rhos)
    for layer in range(2):
        f64 = [s.map(torch.Tensor.double) for s in (states[layer], inits[layer])]
        want, ref = reference_write(*f64, ks[layer].double(), vs[layer].double(), rhos[layer].double())
        assert_update_close([t.double() for t in got[layer]], want, f64[0], 1e-4)
        for name in ("loss", "grad_sq", "curvature", "q", "b", "ell", "eta", "beta"):
            a = getattr(got_stats[layer], name).double()
            torch.testing.assert_close(a, ref[name], rtol=2e-4, atol=1e-7, msg=f"layer {layer} {name}")


@torch.no_grad()
def test_masked_rows_are_bit_exact_and_others_unaffected():
    states, inits, ks, vs, rhos = make_layers()
    mask = torch.tensor([True, False, True])
    got, stats = fused_writes(states, inits, ks, vs, rhos, mask=mask)
    full, _ = fused_writes(states, inits, ks, vs, rhos)
    for layer in range(len(states)):
        for g, f, b in zip(got[layer], full[layer], states[layer]):
            assert torch.equal(g[1], b[1])
            assert not torch.equal(g[0], b[0])
            assert torch.equal(g[0], f[0]) and torch.equal(g[2], f[2])
        assert torch.all(stats[layer].step[1] == 0) and torch.all(stats[layer].step[0] > 0)


@torch.no_grad()
def test_first_write_from_init_has_novelty_one():
    states, inits, ks, vs, rhos = make_layers(drift=0.0)
    _, stats = fused_writes(states, inits, ks, vs, rhos)
    for st in stats:
        assert torch.all(st.novelty == 1.0) and torch.all(st.align == 0.0)


@torch.no_grad()
def test_consistent_bindings_barely_move_the_state():
    """V = f_W(K): the loss is at rounding level, so is the step times the gradient."""
    states, inits, ks, _, rhos = make_layers()
    vs = [memory.read(s, k) for s, k in zip(states, ks)]
    got, stats = fused_writes(states, inits, ks, vs, rhos)
    for g, b, st in zip(got, states, stats):
        assert torch.all(st.loss < 1e-12)
        for x, y in zip(g, b):
            assert (x - y).abs().max() <= 1e-6 * y.abs().max()


@torch.no_grad()
def test_write_lowers_loss_on_written_bindings():
    states, inits, ks, vs, rhos = make_layers()
    got, before = fused_writes(states, inits, ks, vs, rhos)
    _, after = fused_writes(got, inits, ks, vs, rhos)
    for b, a in zip(before, after):
        assert torch.all(a.loss < b.loss)


@torch.no_grad()
def test_threads_do_not_change_results():
    states, inits, ks, vs, rhos = make_layers(layers=4, batch=4)
    one, s1 = fused_writes(states, inits, ks, vs, rhos, threads=1)
    two, s2 = fused_writes(states, inits, ks, vs, rhos, threads=3)
    for a, b in zip(one + [tuple(st) for st in s1], two + [tuple(st) for st in s2]):
        assert all(torch.equal(x, y) for x, y in zip(a, b))


def test_supports_only_what_the_kernel_handles():
    states, inits, ks, vs, rhos = make_layers(layers=1)
    with torch.no_grad():
        assert cpu_write.supports(states, ks)
        assert not cpu_write.supports([s.map(torch.Tensor.double) for s in states], ks)
        strided = [FastState(s.w1.transpose(0, 1).contiguous().transpose(0, 1), *s[1:]) for s in states]
        assert not cpu_write.supports(strided, ks)
        n8 = make_layers(layers=1)[0]
        assert not cpu_write.supports(n8, [k[:, :, :8] for k in ks])
    assert not cpu_write.supports(states, ks)  # autograd on: the training path stays in torch


@torch.no_grad()
def test_bad_input_is_refused_and_changes_nothing():
    states, inits, ks, vs, rhos = make_layers()
    before = clone(states)
    with pytest.raises(ValueError, match="values"):
        cpu_write.write_layers(states, inits, ks, [v[:, :, :8] for v in vs], multipliers(rhos))
    with pytest.raises(ValueError, match="mask"):
        cpu_write.write_layers(states, inits, ks, vs, multipliers(rhos), mask=torch.ones(3))
    with pytest.raises(ValueError, match="length"):
        cpu_write.write_layers(states, inits[:1], ks, vs, multipliers(rhos))
    with pytest.raises(ValueError, match="multipliers"):
        cpu_write.write_layers(states, inits, ks, vs, torch.ones(3, 1))
    with pytest.raises(ValueError, match="share storage"):
        cpu_write.write_layers([states[0]] * 3, inits, ks, vs, multipliers(rhos))
    for a, b in zip(states, before):
        assert all(torch.equal(x, y) for x, y in zip(a, b))


def _probe_availability(env: dict[str, str]) -> str:
    code = "from t2mem.kernels import cpu_write as c; print(c.available(), c.unavailable_reason())"
    out = subprocess.run(
        [sys.executable, "-c", code], env={**os.environ, **env}, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


@pytest.mark.slow  # Python processes that build the kernel
def test_missing_or_broken_compiler_falls_back(tmp_path):
    missing = _probe_availability({"CC": "no-such-compiler", "T2MEM_KERNEL_CACHE": str(tmp_path)})
    assert missing.startswith("False no C compiler")
    broken = _probe_availability({"CC": "false", "T2MEM_KERNEL_CACHE": str(tmp_path)})
    assert broken.startswith("False") and "failed to build" in broken


@pytest.mark.slow  # Python processes that build the kernel
def test_build_is_cached_per_source(tmp_path):
    env = {"T2MEM_KERNEL_CACHE": str(tmp_path)}
    assert _probe_availability(env) == "True None"
    built = list(tmp_path.glob("cpu_write-*.so"))
    assert len(built) == 1
    stamp = built[0].stat().st_mtime_ns
    assert _probe_availability(env) == "True None"
    assert [p.stat().st_mtime_ns for p in tmp_path.glob("cpu_write-*.so")] == [stamp]


@pytest.mark.slow  # Python processes that build the kernel
def test_unwritable_cache_falls_back_to_the_temp_folder(tmp_path):
    env = {"T2MEM_KERNEL_CACHE": "/proc/t2mem-no-such-folder/cache", "TMPDIR": str(tmp_path)}
    assert _probe_availability(env) == "True None"
    assert len(list(tmp_path.glob("t2mem-kernels-*/cpu_write-*.so"))) == 1
