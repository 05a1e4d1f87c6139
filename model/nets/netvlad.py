"""NetVLAD (Arandjelovic et al., CVPR 2016): a learnable VLAD pooling of a dense local feature map.

    a_k(x_i) = softmax_k(w_k . x_i + b_k)           soft assignment of each position to K clusters (1x1 conv)
    V_k = sum_i a_k(x_i) (x_i - c_k)                 residuals to each cluster centre, weighted
    V = L2(flatten(L2 per cluster(V)))              intra-normalisation, then the whole K * C vector
Descriptors are K * C wide; the networks that use it reduce them with a Linear layer.
"""

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class NetVLAD(nn.Module):
    def __init__(self, channels: int, clusters: int = 64):
        super().__init__()
        self.assign = nn.Conv2d(channels, clusters, kernel_size=1)
        self.centres = nn.Parameter(torch.randn(clusters, channels) * 0.1)
        self.channels = channels
        self.clusters = clusters

    @property
    def out_dim(self) -> int:
        return self.channels * self.clusters

    def forward(self, x: Tensor) -> Tensor:
        """B x C x H x W -> B x (K * C)."""
        soft = F.softmax(self.assign(x).flatten(2), dim=1)  # B x K x N
        features = x.flatten(2)  # B x C x N
        # sum_i a_ki x_i - (sum_i a_ki) c_k
        vlad = torch.bmm(soft, features.transpose(1, 2)) - soft.sum(2).unsqueeze(2) * self.centres.unsqueeze(0)
        vlad = F.normalize(vlad, dim=2)
        return F.normalize(vlad.flatten(1), dim=1)
