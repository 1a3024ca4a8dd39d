"""Distributional regression helpers of TD-MPC2: rewards and values are categorical over bins in symlog space."""

import torch as th
import torch.nn.functional as F


def symlog(x: th.Tensor) -> th.Tensor:
    """
    Symmetric log: ``sign(x) * log(1 + |x|)``.

    :param x: any tensor
    :return: tensor of the same shape
    """
    return th.sign(x) * th.log1p(th.abs(x))


def symexp(x: th.Tensor) -> th.Tensor:
    """
    Inverse of :func:`symlog`: ``sign(x) * (exp(|x|) - 1)``.

    :param x: any tensor
    :return: tensor of the same shape
    """
    return th.sign(x) * th.expm1(th.abs(x))


def two_hot(x: th.Tensor, num_bins: int, vmin: float, vmax: float) -> th.Tensor:
    """
    Two-hot encoding of scalars in symlog space: the mass is split between the two nearest bins
    so that the expectation over the bins equals ``symlog(x)`` (clamped to ``[vmin, vmax]``).

    :param x: scalars of shape (..., 1)
    :param num_bins: number of bins
    :param vmin: lowest bin (symlog space)
    :param vmax: highest bin (symlog space)
    :return: target probabilities of shape (..., num_bins)
    """
    bin_size = (vmax - vmin) / (num_bins - 1)
    position = (symlog(x).clamp(vmin, vmax) - vmin) / bin_size
    # nan_to_num only keeps the index valid: a NaN target still yields NaN weights, so the loss reports it.
    lower = position.floor().nan_to_num(0.0).clamp(0, num_bins - 1)
    upper_weight = position - lower
    lower_index = lower.long()
    upper_index = (lower_index + 1).clamp(max=num_bins - 1)
    target = th.zeros(*x.shape[:-1], num_bins, dtype=x.dtype, device=x.device)
    target.scatter_add_(-1, lower_index, 1.0 - upper_weight)
    target.scatter_add_(-1, upper_index, upper_weight)
    return target


def two_hot_inv(logits: th.Tensor, bins: th.Tensor) -> th.Tensor:
    """
    Scalar value of categorical logits: ``symexp(sum(softmax(logits) * bins))``.

    :param logits: logits of shape (..., num_bins)
    :param bins: bin centres in symlog space, shape (num_bins,)
    :return: scalars of shape (..., 1)
    """
    return symexp(F.softmax(logits, dim=-1) @ bins.unsqueeze(-1))


def soft_ce(logits: th.Tensor, target: th.Tensor, num_bins: int, vmin: float, vmax: float) -> th.Tensor:
    """
    Cross-entropy between categorical logits and the two-hot encoding of scalar targets.

    :param logits: logits of shape (..., num_bins)
    :param target: scalar targets of shape (..., 1), broadcastable to the logits' leading shape
    :param num_bins: number of bins
    :param vmin: lowest bin (symlog space)
    :param vmax: highest bin (symlog space)
    :return: loss of shape (..., 1)
    """
    target_probs = two_hot(target, num_bins, vmin, vmax)
    return -(target_probs * F.log_softmax(logits, dim=-1)).sum(-1, keepdim=True)
