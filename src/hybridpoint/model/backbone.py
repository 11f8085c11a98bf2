"""KPConv-FPN backbone for any number of stages (3DMatch: 4, KITTI: 5), as GeoTransformer's."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch
import torch.nn as nn

from ..config import BackboneConfig, PyramidConfig
from .kpconv import (ConvBlock, KPConv, LastUnaryBlock, NormSplit, ResidualBlock, UnaryBlock, nearest_upsample,
                     norm_split, point_shapes, query_normals)
from .stages import Patches


@dataclass
class ReferenceCache:
    """What a pass over one [ref, src] pair leaves to later passes that move only the source (a rotation
    search): the reference's rows of every output level and its share of every GroupNorm's statistics.

    Empty, it makes the next backbone pass record (the outputs are bitwise those without it); filled, the next
    passes run the source's rows only, normalised as if the recorded reference rows were in the batch, and put
    the recorded reference features in front. The reference's features then stay those of the first pass: a
    full pass over [ref, turned src] would shift them (GroupNorm pools both clouds; 8-34 % in relative norm on
    synthetic rooms), so search passes differ from full ones, but were right as often on synthetic rooms (14 and
    15 of 153 passes, every seed within 45° of the truth right both ways)."""

    features: list[torch.Tensor] | None = None  # per output level, the reference's rows
    split: NormSplit | None = None
    # What a rigid move of the source leaves unchanged, from the first pass (HybridPoint.match_pair): the
    # point-to-node partition and both clouds' geometric structure embeddings.
    patches: Patches | None = None
    embeddings: tuple[torch.Tensor, torch.Tensor] | None = None


# The shape channels enter scaled: Adam moves every weight by about the learning rate a step, so a channel's
# contribution moves with its input's size. Unscaled ([0, 1]), the zero weights of a run extended with them
# (training/extend.py) reached 0.005 in 450 steps against 0.13 for the constant channel's.
SHAPE_SCALE = 10.0


class KPConvFPN(nn.Module):
    """Encoder stages ``encoder{s}_{1,2,3}`` and decoders ``decoder{s}`` named as in the reference.

    Stage s (1-based) ends with ``init_dim * 2**s`` channels on pyramid level s-1; decoders go back up to
    level 1, whose features (``output_dim`` wide) are the fine features.
    """

    def __init__(self, cfg: BackboneConfig, pyramid: PyramidConfig):
        super().__init__()
        self.num_stages = pyramid.num_stages
        d, k, gn = cfg.init_dim, cfg.kernel_size, cfg.group_norm
        r = pyramid.init_radius
        s = cfg.init_sigma
        lf = self.local_frames = cfg.local_frames
        self.shape_features, self.init_radius = cfg.shape_features, r
        in_dim = cfg.input_dim + (3 if cfg.shape_features else 0)
        self.encoder1_1 = ConvBlock(in_dim, d, k, r, s, gn, local_frames=lf)
        self.encoder1_2 = ResidualBlock(d, 2 * d, k, r, s, gn, local_frames=lf)
        for stage in range(2, self.num_stages + 1):
            c_in, c_out = d * 2 ** (stage - 1), d * 2**stage
            r_prev, s_prev = r * 2 ** (stage - 2), s * 2 ** (stage - 2)
            r_cur, s_cur = r * 2 ** (stage - 1), s * 2 ** (stage - 1)
            setattr(self, f"encoder{stage}_1", ResidualBlock(c_in, c_in, k, r_prev, s_prev, gn, strided=True,
                                                             local_frames=lf))
            setattr(self, f"encoder{stage}_2", ResidualBlock(c_in, c_out, k, r_cur, s_cur, gn, local_frames=lf))
            setattr(self, f"encoder{stage}_3", ResidualBlock(c_out, c_out, k, r_cur, s_cur, gn, local_frames=lf))
        for stage in range(self.num_stages - 1, 2, -1):
            setattr(self, f"decoder{stage}", UnaryBlock(3 * d * 2**stage, d * 2**stage, gn))
        self.decoder2 = LastUnaryBlock(3 * d * 4, cfg.output_dim)

    def reset_kernel_points(self, seed: int | None = None) -> None:
        """Draw fresh KPConv kernel dispositions (a new model; checkpoints carry their own)."""
        rng = np.random.default_rng(seed)
        for module in self.modules():
            if isinstance(module, KPConv):
                module.reset_parameters(rng)

    def forward(self, feats: torch.Tensor, points: list[torch.Tensor], neighbors: list[torch.Tensor],
                subsampling: list[torch.Tensor], upsampling: list[torch.Tensor],
                lengths: list[torch.Tensor] | None = None) -> list[torch.Tensor]:
        """
        Args:
            feats: (N0, input_dim) input features (ones).
            points / neighbors: per level (N_i, 3) / (N_i, H_i).
            subsampling / upsampling: per level i < S-1, (N_{i+1}, H) / (N_i, H).
            lengths: per level (B,) points of each stacked cloud; needed with ``local_frames`` only.
        Returns:
            features per level 1..S-1: ``[(N_1, output_dim), (N_2, ...), ..., (N_{S-1}, init_dim * 2**S)]``.
        """
        return self._encode_decode(feats, points, neighbors, subsampling, upsampling, self._centres(points, lengths))

    def _centres(self, points: list[torch.Tensor], lengths: list[torch.Tensor] | None) -> list[torch.Tensor] | None:
        """Per level (N_i, 3): the centroid of each point's cloud at level 0 (``local_frames`` only, else None)."""
        if not self.local_frames:
            return None
        if lengths is None:
            raise ValueError("a backbone with local frames needs the clouds' lengths")
        counts = [[int(n) for n in level] for level in lengths]
        centroids = torch.stack([c.mean(dim=0) for c in torch.split(points[0], counts[0])])  # (B, 3)
        return [torch.repeat_interleave(centroids, torch.as_tensor(n, device=centroids.device), dim=0)
                for n in counts[:len(points)]]

    def forward_with_reference(self, feats: torch.Tensor, points: list[torch.Tensor],
                               neighbors: list[torch.Tensor], subsampling: list[torch.Tensor],
                               upsampling: list[torch.Tensor], ref_lengths: list[int],
                               reference: ReferenceCache) -> list[torch.Tensor]:
        """:meth:`forward` on one stacked [ref, src] pair (``ref_lengths``: the reference's rows per level),
        recording into an empty ``reference`` or running only the source's rows against a filled one."""
        centres = self._centres(points, [torch.as_tensor([n, len(p) - n]) for p, n in zip(points, ref_lengths)]) \
            if self.local_frames else None
        if reference.features is None:
            split = NormSplit({len(p): n for p, n in zip(points, ref_lengths)})
            with norm_split(split):
                outputs = self._encode_decode(feats, points, neighbors, subsampling, upsampling, centres)
            reference.features = [out[:n] for out, n in zip(outputs, ref_lengths[1:])]
            reference.split = split
            return outputs
        n = ref_lengths
        # Source rows only; indices into level i (neighbours, the pad row included) shift by the n[i] rows dropped.
        src_points = [p[k:] for p, k in zip(points, n)]
        src_neighbors = [nb[k:] - k for nb, k in zip(neighbors, n)]
        src_down = [d[n[i + 1]:] - n[i] for i, d in enumerate(subsampling)]
        src_up = [u[n[i]:] - n[i + 1] for i, u in enumerate(upsampling)]
        src_centres = None if centres is None else [c[k:] for c, k in zip(centres, n)]
        with norm_split(replace(reference.split, replaying=True, position=0)):
            src_out = self._encode_decode(feats[n[0]:], src_points, src_neighbors, src_down, src_up, src_centres)
        return [torch.cat([ref, src], 0) for ref, src in zip(reference.features, src_out)]

    def _encode_decode(self, feats: torch.Tensor, points: list[torch.Tensor], neighbors: list[torch.Tensor],
                       subsampling: list[torch.Tensor], upsampling: list[torch.Tensor],
                       centres: list[torch.Tensor] | None = None) -> list[torch.Tensor]:
        def normals(block: nn.Module, lv: int, supports: torch.Tensor, indices: torch.Tensor):
            """The queries' normals for ``block``'s KPConv (``local_frames``), shared by the blocks that follow."""
            if centres is None:
                return None
            return query_normals(points[lv], supports, indices, centres[lv], block.KPConv.radius)

        if self.shape_features:  # (N0, input_dim) -> (N0, input_dim + 3)
            shapes = point_shapes(points[0], neighbors[0], self.init_radius)  # (N0, 3)
            feats = torch.cat([feats, SHAPE_SCALE * shapes], 1)
        n = normals(self.encoder1_1, 0, points[0], neighbors[0])
        x = self.encoder1_1(feats, points[0], points[0], neighbors[0], n)
        x = self.encoder1_2(x, points[0], points[0], neighbors[0], n)
        encoded = [x]
        for stage in range(2, self.num_stages + 1):
            lv = stage - 1
            strided, second, third = (getattr(self, f"encoder{stage}_{i}") for i in (1, 2, 3))
            x = strided(x, points[lv], points[lv - 1], subsampling[lv - 1],
                        normals(strided, lv, points[lv - 1], subsampling[lv - 1]))
            n = normals(second, lv, points[lv], neighbors[lv])
            x = second(x, points[lv], points[lv], neighbors[lv], n)
            x = third(x, points[lv], points[lv], neighbors[lv], n)
            encoded.append(x)
        outputs = [x]
        latent = x
        for stage in range(self.num_stages - 1, 1, -1):
            lv = stage - 1
            latent = torch.cat([nearest_upsample(latent, upsampling[lv]), encoded[lv]], dim=1)
            latent = getattr(self, f"decoder{stage}")(latent)
            outputs.append(latent)
        outputs.reverse()
        return outputs
