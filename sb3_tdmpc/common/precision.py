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

``precision="bfloat16-simulated"`` computes bfloat16's numbers with float32 arithmetic, on any device: every matrix
product gets the bfloat16-rounded inputs (held in float32, where their products are exact), accumulates in float32 and
rounds its result to bfloat16 once, exactly where the ``"bfloat16"`` path rounds, forward and backward (autograd rounds
the gradients at the same casts). It differs from ``"bfloat16"`` only in the order of the float32 sums inside a product
(as two float32 BLAS kernels do), and runs at about float32's speed. It is meant for measuring how bfloat16 learns on a
machine without bfloat16 units (where ``"bfloat16"`` itself is refused, its emulated products being ~50x slower); it is
never faster than float32.
"""

from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar

import torch as th

PRECISIONS = ("float32", "bfloat16", "bfloat16-simulated", "auto")
# The dtypes of the matrix products a device can run (for the benchmarks' GEMM probes).
DTYPES = {"float32": th.float32, "bfloat16": th.bfloat16}
# Each resolved precision: the dtype the products' inputs and results are rounded to, and whether the products are
# computed in float32 arithmetic on those rounded values (simulated) instead of by the device's kernels for that dtype.
PRODUCT_FORMATS = {
    "float32": (th.float32, False),
    "bfloat16": (th.bfloat16, False),
    "bfloat16-simulated": (th.bfloat16, True),
}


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
    :param precision: "float32", "bfloat16", "bfloat16-simulated" or "auto"
    :param device: the device the model runs on
    :return: "float32", "bfloat16" or "bfloat16-simulated"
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
            "and slower than float32. Use precision='float32' (or 'auto', which picks bfloat16 only where it is native); "
            "to measure how bfloat16's rounding learns on this device, at float32's speed, use 'bfloat16-simulated'."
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


def to_product(x: th.Tensor, dtype: th.dtype, simulated: bool = False) -> th.Tensor:
    """
    An input of a matrix product computed in ``dtype``.

    :param x: a float32 tensor
    :param dtype: the matrix-product dtype
    :param simulated: hold the values rounded to ``dtype`` in float32 (``"bfloat16-simulated"``)
    :return: ``x`` rounded to ``dtype``, in ``dtype`` (or in float32 when simulated)
    """
    rounded = x.to(dtype)
    return rounded.float() if simulated else rounded


def from_product(product: th.Tensor, dtype: th.dtype, simulated: bool = False) -> th.Tensor:
    """
    The float32 result of a matrix product of :func:`to_product` inputs, rounded once to ``dtype`` as the device's
    kernel rounds its float32 accumulator.

    :param product: the product, in ``dtype`` (or in float32 when simulated)
    :param dtype: the matrix-product dtype
    :param simulated: the product was computed in float32 arithmetic and still has to be rounded
    :return: the product in float32
    """
    return product.to(dtype).float() if simulated else product.float()


class _RoundGradient(th.autograd.Function):
    """The identity, whose backward rounds the gradient to a dtype (and returns it in float32)."""

    @staticmethod
    def forward(ctx, x: th.Tensor, dtype: th.dtype) -> th.Tensor:
        ctx.dtype = dtype
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad: th.Tensor) -> tuple[th.Tensor, None]:
        return grad.to(ctx.dtype).float(), None


def round_gradient(x: th.Tensor, dtype: th.dtype) -> th.Tensor:
    """
    ``x``, with its gradient rounded to ``dtype`` on the way back: where a simulated product's input is a broadcast
    view (one latent expanded over the ensemble members), the bfloat16 path sums the members' bfloat16 gradients of
    that view, each of them rounded; so does the simulation with this.

    :param x: a float32 tensor
    :param dtype: the matrix-product dtype
    :return: ``x`` (a view of it), or ``x`` itself when no gradient flows to it
    """
    return _RoundGradient.apply(x, dtype) if x.requires_grad and th.is_grad_enabled() else x


def cast_weight(weight: th.Tensor, dtype: th.dtype, simulated: bool = False) -> th.Tensor:
    """
    ``to_product(weight, dtype, simulated)``, reused within :func:`reuse_weight_casts` when no gradient flows to
    ``weight``.

    :param weight: a parameter (or a view or detached copy of one)
    :param dtype: the matrix-product dtype
    :param simulated: round to ``dtype`` but keep float32 (``"bfloat16-simulated"``)
    :return: the weight in ``dtype`` (rounded to it, in float32, when simulated)
    """
    if weight.dtype == dtype:
        return weight
    if th.compiler.is_compiling():  # the compiler fuses the casts (and cannot trace the ContextVar's get)
        return to_product(weight, dtype, simulated)
    cache = _weight_casts.get()
    if cache is None or (weight.requires_grad and th.is_grad_enabled()):
        return to_product(weight, dtype, simulated)
    key = (weight.data_ptr(), weight.shape, weight.stride(), dtype, simulated)
    cast = cache.get(key)
    if cast is None:
        cast = cache[key] = to_product(weight, dtype, simulated)
    return cast
