"""Small tensor helpers shared by the model modules."""

from __future__ import annotations

import torch


def gather_rows(x: torch.Tensor, indices: torch.Tensor) -> torch.Tensor:
    """``x[indices]`` for an integer index array of any shape: (N, C...), (*I) -> (*I, C...).

    ``index_select`` on the flattened indices is about twice as fast as advanced indexing on CPU."""
    return torch.index_select(x, 0, indices.reshape(-1)).reshape(*indices.shape, *x.shape[1:])
