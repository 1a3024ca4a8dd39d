"""Building blocks of the TD-MPC2 world model: LayerNorm+Mish MLPs, SimNorm and a batched Q-ensemble."""

import math

import torch as th
import torch.nn.functional as F
from torch import nn


class SimNorm(nn.Module):
    """
    Simplicial normalisation (TD-MPC2, Sec. 3): split the vector into groups of ``simnorm_dim``
    and apply a softmax to each group.

    :param simnorm_dim: size of each group
    """

    def __init__(self, simnorm_dim: int):
        super().__init__()
        self.simnorm_dim = simnorm_dim

    def forward(self, x: th.Tensor) -> th.Tensor:
        shape = x.shape
        return F.softmax(x.view(*shape[:-1], -1, self.simnorm_dim), dim=-1).view(shape)

    def extra_repr(self) -> str:
        return f"simnorm_dim={self.simnorm_dim}"


def normed_linear(in_dim: int, out_dim: int, dropout: float = 0.0, activation: nn.Module | None = None) -> nn.Sequential:
    """
    ``Linear -> [Dropout] -> LayerNorm -> activation`` (Mish unless another activation is given).

    :param in_dim: input features
    :param out_dim: output features
    :param dropout: dropout probability after the linear layer (0 disables it)
    :param activation: activation module, Mish by default
    :return: the block
    """
    block: list[nn.Module] = [nn.Linear(in_dim, out_dim)]
    if dropout > 0:
        block.append(nn.Dropout(dropout))
    block += [nn.LayerNorm(out_dim), activation if activation is not None else nn.Mish()]
    return nn.Sequential(*block)


def mlp(
    in_dim: int, hidden_dims: list[int], out_dim: int, output_activation: nn.Module | None = None, dropout: float = 0.0
) -> nn.Sequential:
    """
    MLP of :func:`normed_linear` blocks. The last layer is a plain ``Linear`` unless ``output_activation``
    is given (e.g. :class:`SimNorm`), in which case it is a normed block with that activation.

    :param in_dim: input features
    :param hidden_dims: width of each hidden layer
    :param out_dim: output features
    :param output_activation: activation of the output block (None: plain linear output)
    :param dropout: dropout probability, applied after the first layer only
    :return: the network
    """
    dims = [in_dim, *hidden_dims]
    layers: list[nn.Module] = [normed_linear(dims[i], dims[i + 1], dropout * (i == 0)) for i in range(len(dims) - 1)]
    if output_activation is None:
        layers.append(nn.Linear(dims[-1], out_dim))
    else:
        layers.append(normed_linear(dims[-1], out_dim, activation=output_activation))
    return nn.Sequential(*layers)


class EnsembleLinear(nn.Module):
    """
    ``num_members`` independent linear layers held in one weight tensor, evaluated with one batched matmul.

    :param num_members: ensemble size
    :param in_dim: input features
    :param out_dim: output features
    """

    def __init__(self, num_members: int, in_dim: int, out_dim: int):
        super().__init__()
        self.weight = nn.Parameter(th.empty(num_members, in_dim, out_dim))
        self.bias = nn.Parameter(th.zeros(num_members, 1, out_dim))
        # Same default as nn.Linear, before the TD-MPC2 initialisation overrides it.
        bound = 1 / math.sqrt(in_dim)
        nn.init.uniform_(self.weight, -bound, bound)

    def forward(self, x: th.Tensor, members: th.Tensor | None = None, detach: bool = False) -> th.Tensor:
        """
        :param x: (num_members or len(members), N, in_dim), or (N, in_dim) shared by all members
        :param members: indices of the members to evaluate (None: all)
        :param detach: use the parameters without gradient (inputs keep theirs)
        :return: (members, N, out_dim)
        """
        weight, bias = self.weight, self.bias
        if members is not None:
            weight, bias = weight[members], bias[members]
        if detach:
            weight, bias = weight.detach(), bias.detach()
        if x.dim() == 2:
            return th.matmul(x, weight) + bias
        return th.baddbmm(bias, x, weight)

    def extra_repr(self) -> str:
        members, in_dim, out_dim = self.weight.shape
        return f"num_members={members}, in_dim={in_dim}, out_dim={out_dim}"


class EnsembleLayerNorm(nn.Module):
    """
    LayerNorm with separate affine parameters per ensemble member.

    :param num_members: ensemble size
    :param dim: normalised features
    """

    def __init__(self, num_members: int, dim: int):
        super().__init__()
        self.weight = nn.Parameter(th.ones(num_members, 1, dim))
        self.bias = nn.Parameter(th.zeros(num_members, 1, dim))

    def forward(self, x: th.Tensor, members: th.Tensor | None = None, detach: bool = False) -> th.Tensor:
        weight, bias = self.weight, self.bias
        if members is not None:
            weight, bias = weight[members], bias[members]
        if detach:
            weight, bias = weight.detach(), bias.detach()
        return F.layer_norm(x, x.shape[-1:]) * weight + bias


class QEnsemble(nn.Module):
    """
    ``num_q`` Q-function MLPs (``Linear -> Dropout -> LayerNorm -> Mish``, then normed hidden layers, then a linear
    output of ``num_bins`` logits) whose layers each hold all members, so any subset of heads is one batched call.

    :param num_q: number of Q heads
    :param in_dim: input features (latent + action)
    :param hidden_dims: width of each hidden layer
    :param num_bins: output logits per head
    :param dropout: dropout probability after the first layer
    """

    def __init__(self, num_q: int, in_dim: int, hidden_dims: list[int], num_bins: int, dropout: float):
        super().__init__()
        self.num_q = num_q
        self.dropout = dropout
        dims = [in_dim, *hidden_dims]
        self.hidden_linears = nn.ModuleList(EnsembleLinear(num_q, dims[i], dims[i + 1]) for i in range(len(hidden_dims)))
        self.hidden_norms = nn.ModuleList(EnsembleLayerNorm(num_q, dim) for dim in hidden_dims)
        self.output_linear = EnsembleLinear(num_q, dims[-1], num_bins)

    def forward(self, x: th.Tensor, members: th.Tensor | None = None, detach: bool = False) -> th.Tensor:
        """
        :param x: inputs (N, in_dim)
        :param members: indices of the heads to evaluate (None: all)
        :param detach: evaluate with the parameters detached (gradients only flow to ``x``)
        :return: logits (heads, N, num_bins)
        """
        for i, (linear, norm) in enumerate(zip(self.hidden_linears, self.hidden_norms, strict=True)):
            x = linear(x, members, detach)
            if i == 0 and self.dropout > 0:
                x = F.dropout(x, self.dropout, self.training)
            x = F.mish(norm(x, members, detach))
        return self.output_linear(x, members, detach)
