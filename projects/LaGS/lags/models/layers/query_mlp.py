"""The prediction MLP of queries in the released LaGS model (its ``QueryDecoder``): the decoder's class,
box and mask heads, the Gaussian heads of the encoder and the ST-Refiner's heads."""

from __future__ import annotations

from torch import nn


class LaGSQueryMLP(nn.Sequential):
    """``num_hidden`` x (Linear, LayerNorm or Identity, ReLU), then a Linear to ``out_dims``.

    Submodule indices are 3 per hidden layer (0, 1, 2, 3, ...), the output Linear last, so that the
    state-dict keys follow the released checkpoint's ``QueryDecoder`` one to one.

    Args:
        embed_dims: input and hidden width C.
        out_dims: output width.
        num_hidden: hidden layers (released: 2).
        with_norm: LayerNorm after each hidden Linear (released: the class heads).
    """

    def __init__(self, embed_dims: int, out_dims: int, num_hidden: int = 2, with_norm: bool = False) -> None:
        if num_hidden < 0:
            raise ValueError(f'LaGSQueryMLP: num_hidden must be >= 0, got {num_hidden}')
        layers: list[nn.Module] = []
        for _ in range(num_hidden):
            layers += [
                nn.Linear(embed_dims, embed_dims),
                nn.LayerNorm(embed_dims) if with_norm else nn.Identity(),
                nn.ReLU(inplace=True),
            ]
        super().__init__(*layers, nn.Linear(embed_dims, out_dims))
        self.out_dims = out_dims
