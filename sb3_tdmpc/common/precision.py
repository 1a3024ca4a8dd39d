"""
Which numbers TD-MPC2 computes in which floating-point format: the one place that decides it.

``precision="float32"`` (the default) computes everything in float32, bit for bit as before this setting existed.

``precision="bfloat16"`` runs the matrix products (every ``Linear``, the Q-ensemble's batched matmuls and the pixel
encoder's convolutions, forward and backward) with bfloat16 inputs: the activation and the weight are rounded to
bfloat16 (8 significant bits), the products are accumulated in float32 by the BLAS/oneDNN/cuBLAS kernel and the
result is rounded to bfloat16 once, then the float32 bias is added, which brings the output back to float32.
Everything else stays float32:

- master weights, gradients as the optimizers see them, both Adam states and the target Q-ensemble;
- the activations between layers, LayerNorm, Mish, SimNorm (so the latents) and dropout. On CPUs with AMX /
  AVX512-BF16, elementwise passes over bfloat16 tensors are about 2x slower than over float32 ones (PyTorch converts
  each element to float32 and back in every operation), while one conversion costs about as much as one cheap pass;
  so the activations are converted to bfloat16 only as the input of a matrix product;
- the two-hot / symlog heads (softmax over the bins, the scalar value), every loss (soft cross-entropy, MSE, BCE),
  the running Q scale (percentiles), the policy's Gaussian and tanh math, and all of MPPI (scores, elite weights,
  mean/std, sampling). ``predict`` returns float32 actions.

So a bfloat16 model differs from a float32 one only through the rounding of the matrix-product inputs and outputs
(relative error about 2^-9 per product); its weights and saved files are float32 and it can be switched back to
``"float32"`` at any time.

``precision="auto"`` is bfloat16 where the device multiplies bfloat16 natively (CUDA compute capability >= 8.0, or a
CPU with AMX-BF16 or AVX512-BF16) and float32 elsewhere.
"""

from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar

import torch as th

PRECISIONS = ("float32", "bfloat16", "auto")
DTYPES = {"float32": th.float32, "bfloat16": th.bfloat16}


def native_bfloat16(device: th.device | str) -> bool:
    """
    Whether ``device`` multiplies bfloat16 matrices in hardware.

    :param device: a torch device
    :return: True for CUDA devices of compute capability >= 8.0 (Ampere and newer) and CPUs with AMX-BF16 or
        AVX512-BF16 (as detected by torch); False otherwise (other CPUs emulate bfloat16: on an AVX2-only AMD EPYC
        a 1024^3 bfloat16 product ran about 50x slower than the float32 one)
    """
    device = th.device(device)
    if device.type == "cuda":
        return th.cuda.is_available() and th.cuda.get_device_capability(device)[0] >= 8
    if device.type == "cpu":
        checks = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")
        return any(getattr(th.cpu, name, lambda: False)() for name in checks)
    return False


def resolve_precision(precision: str, device: th.device | str) -> str:
    """
    :param precision: "float32", "bfloat16" or "auto"
    :param device: the device the model runs on
    :return: "float32" or "bfloat16"
    :raises ValueError: for an unknown name, or "bfloat16" on a device without native bfloat16 matrix products
    """
    if precision not in PRECISIONS:
        raise ValueError(f"precision={precision!r}: choose one of {PRECISIONS}.")
    if precision == "auto":
        return "bfloat16" if native_bfloat16(device) else "float32"
    if precision == "bfloat16" and not native_bfloat16(device):
        raise ValueError(
            f"precision='bfloat16' needs a device that multiplies bfloat16 natively (a CUDA GPU of compute capability "
            f">= 8.0, or a CPU with AMX or AVX512-BF16); {th.device(device)} has none here, so bfloat16 would be emulated "
            "and slower than float32. Use precision='float32' (or 'auto', which picks bfloat16 only where it is native)."
        )
    return precision


# Weights converted to bfloat16 inside `reuse_weight_casts()`, keyed by the parameter's storage and layout.
_weight_casts: ContextVar[dict[tuple, th.Tensor] | None] = ContextVar("weight_casts", default=None)


@contextmanager
def reuse_weight_casts() -> Iterator[None]:
    """
    Within this block, :func:`cast_weight` converts each weight at most once: for a planning call, where the weights
    do not change but every network is evaluated for every step and iteration. Only for code that does not modify
    the weights inside the block; casts that autograd must see (weights that need a gradient) are never cached.
    """
    token = _weight_casts.set({})
    try:
        yield
    finally:
        _weight_casts.reset(token)


def cast_weight(weight: th.Tensor, dtype: th.dtype) -> th.Tensor:
    """
    ``weight.to(dtype)``, reused within :func:`reuse_weight_casts` when no gradient flows to ``weight``.

    :param weight: a parameter (or a view or detached copy of one)
    :param dtype: the matrix-product dtype
    :return: the weight in ``dtype``
    """
    if weight.dtype == dtype:
        return weight
    cache = _weight_casts.get()
    if cache is None or (weight.requires_grad and th.is_grad_enabled()) or th.compiler.is_compiling():
        return weight.to(dtype)
    key = (weight.data_ptr(), weight.shape, weight.stride(), dtype)
    cast = cache.get(key)
    if cast is None:
        cast = cache[key] = weight.to(dtype)
    return cast
