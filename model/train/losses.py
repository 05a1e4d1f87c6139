"""The training losses: image triplet (stage 1), local voxel-pixel (stage 2), global (stage 3), and LIP-Loc's CLIP
loss for that baseline.

VXP's distances are Euclidean and its descriptors un-normalised, as the paper's retrieval is; the CLIP loss compares
embeddings by dot product, as LIP-Loc does.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class TripletStats:
    """What one batch-hard triplet step saw; `non_zero_share` drives dynamic batch expansion."""

    loss: float
    num_triplets: int  # anchors that have both a positive and a negative in the batch
    num_non_zero_triplets: int  # of those, the ones still violating the margin
    mean_positive_distance: float  # over kept anchors: mean hardest-positive distance (nan when none kept)
    mean_negative_distance: float  # over kept anchors: mean hardest-negative distance (nan when none kept)

    @property
    def non_zero_share(self) -> float:
        """Share of triplets with a non-zero loss (1.0 for a batch without triplets: nothing to expand for)."""
        return self.num_non_zero_triplets / self.num_triplets if self.num_triplets else 1.0


def _check_masks(descriptors: torch.Tensor, positive_mask: torch.Tensor, negative_mask: torch.Tensor) -> None:
    if descriptors.dim() != 2:
        raise ValueError(f"descriptors must be B x D, got shape {tuple(descriptors.shape)}")
    b = descriptors.shape[0]
    for name, mask in (("positive_mask", positive_mask), ("negative_mask", negative_mask)):
        if mask.shape != (b, b) or mask.dtype != torch.bool:
            raise ValueError(f"{name} must be a {b} x {b} bool tensor, got {mask.dtype} {tuple(mask.shape)}")
    if bool((positive_mask & negative_mask).any()):
        raise ValueError("a pair is marked both positive and negative")


def batch_hard_triplet_loss(
    descriptors: torch.Tensor, positive_mask: torch.Tensor, negative_mask: torch.Tensor, margin: float = 0.3
) -> tuple[torch.Tensor, TripletStats]:
    """Paper eq. 1, L_img = sum [d(a, p) - d(a, n) + m]_+, with batch-hard mining: per anchor the hardest
    positive (largest distance) and hardest negative (smallest distance) inside the batch.

    positive_mask[i, j] / negative_mask[i, j]: sample j is a positive / negative of anchor i (the diagonal is
    ignored: an anchor is never its own positive). Anchors without a positive or without a negative are dropped.
    Reduction: the mean over the non-zero triplets (MinkLoc3D / the release's AvgNonZeroReducer), so that easy
    triplets do not dilute the gradient as the network improves; zero (still differentiable) when none is left.
    The release also enables the "distance swap" of Balntas et al.; the paper does not mention it, so it is not
    used here.
    """
    _check_masks(descriptors, positive_mask, negative_mask)
    b = descriptors.shape[0]
    off_diagonal = ~torch.eye(b, dtype=torch.bool, device=descriptors.device)
    positive_mask = positive_mask & off_diagonal
    negative_mask = negative_mask & off_diagonal
    # The direct (non-matmul) kernel: exact distances, and a zero gradient at zero distance instead of a NaN.
    distances = torch.cdist(descriptors, descriptors, compute_mode="donot_use_mm_for_euclid_dist")
    hardest_positive = distances.masked_fill(~positive_mask, float("-inf")).max(dim=1).values
    hardest_negative = distances.masked_fill(~negative_mask, float("inf")).min(dim=1).values
    keep = positive_mask.any(dim=1) & negative_mask.any(dim=1)
    per_anchor = F.relu(hardest_positive[keep] - hardest_negative[keep] + margin)
    non_zero = per_anchor > 0
    num_non_zero = int(non_zero.sum())
    loss = per_anchor[non_zero].sum() / num_non_zero if num_non_zero else descriptors.sum() * 0.0
    stats = TripletStats(
        loss=float(loss.detach()),
        num_triplets=int(keep.sum()),
        num_non_zero_triplets=num_non_zero,
        mean_positive_distance=float(hardest_positive[keep].detach().mean()) if keep.any() else float("nan"),
        mean_negative_distance=float(hardest_negative[keep].detach().mean()) if keep.any() else float("nan"),
    )
    return loss, stats


def local_loss(
    voxel_features: torch.Tensor,
    image_map: torch.Tensor,
    batch: torch.Tensor,
    v: torch.Tensor,
    u: torch.Tensor,
    depth: torch.Tensor,
    beta: float = 1.0,
) -> torch.Tensor:
    """Paper eq. 4, L_local = sum ||d_i * M_V(u_i, v_i) - M_I(u_i, v_i)||_smooth-L1, over projected voxels.

    voxel_features: K x D projected voxel descriptors; image_map: B x D x h x w local image features of the
    frozen image network (detached here, so no gradient reaches it); batch, v, u: K integer indices (sample,
    row, column) of each voxel's pixel; depth: K positive camera depths in metres.

    Eq. 4 writes the inverse depth d_i as a factor on the voxel descriptor; the release instead multiplies each
    voxel's Smooth L1 loss by 1 / depth, which is what is implemented: closer voxels count more, every voxel gets
    gradient (no z-buffer). Reduction: the inverse-depth-weighted mean, sum_i w_i l_i / sum_i w_i with l_i the
    voxel's Smooth L1 averaged over channels. Normalising by the weights keeps the loss on the Smooth L1 scale
    whatever the number of projected voxels or the scene depth, so batches and datasets stay comparable and the
    learning rate does not depend on them. A batch where no voxel projects gives a zero, differentiable loss.
    """
    if voxel_features.dim() != 2 or image_map.dim() != 4 or voxel_features.shape[1] != image_map.shape[1]:
        raise ValueError(
            f"expected voxel_features K x D and image_map B x D x h x w, got {tuple(voxel_features.shape)} "
            f"and {tuple(image_map.shape)}"
        )
    k = voxel_features.shape[0]
    for name, t in (("batch", batch), ("v", v), ("u", u), ("depth", depth)):
        if t.shape != (k,):
            raise ValueError(f"{name} must have shape ({k},) like voxel_features, got {tuple(t.shape)}")
    if k == 0:
        return voxel_features.sum() * 0.0
    if bool((depth <= 0).any()):
        raise ValueError("depth must be positive for every projected voxel")
    b, _, h, w = image_map.shape
    for name, t, size in (("batch", batch, b), ("v", v, h), ("u", u, w)):
        if bool((t < 0).any()) or bool((t >= size).any()):
            raise ValueError(f"{name} indices must lie in [0, {size}), got range [{int(t.min())}, {int(t.max())}]")
    target = image_map.detach()[batch, :, v, u]  # K x D
    per_voxel = F.smooth_l1_loss(voxel_features, target, reduction="none", beta=beta).mean(dim=1)
    weights = 1.0 / depth.to(per_voxel.dtype)
    return (weights * per_voxel).sum() / weights.sum()


def global_loss(cloud_descriptors: torch.Tensor, image_descriptors: torch.Tensor, beta: float = 1.0) -> torch.Tensor:
    """Paper eq. 5, L_global = sum_i ||f(I_i) - g(P_i)||_smooth-L1, between the point-cloud descriptor g(P_i) and
    the frozen image network's descriptor f(I_i) of the same place (detached: the image side is a fixed target).
    Reduction: the mean over samples and channels (PyTorch's default) instead of the paper's sum, so that the
    loss does not scale with the batch size or the descriptor dimension."""
    if cloud_descriptors.shape != image_descriptors.shape or cloud_descriptors.dim() != 2:
        raise ValueError(
            f"expected two B x D descriptor batches of the same shape, got {tuple(cloud_descriptors.shape)} "
            f"and {tuple(image_descriptors.shape)}"
        )
    return F.smooth_l1_loss(cloud_descriptors, image_descriptors.detach(), beta=beta)


def cross_modal_contrast(
    cloud_descriptors: torch.Tensor, image_descriptors: torch.Tensor, bank: torch.Tensor, negatives: torch.Tensor,
    temperature: float,
) -> torch.Tensor:
    """Not in the paper: InfoNCE of each point-cloud descriptor g(P_i) against its own place's image descriptor
    f(I_i) among the image descriptors of every other training place (`bank`, N x D; negatives[i, j]: bank row j
    is not of sample i's place), logits the negative squared Euclidean distances over `temperature`, the
    distance that retrieval ranks by. The regression of eq. 5 alone is indifferent to how a cloud descriptor's
    error lies against other places; this term is the 3D-2D ranking itself."""
    if negatives.shape != (cloud_descriptors.shape[0], bank.shape[0]) or negatives.dtype != torch.bool:
        raise ValueError(f"negatives must be a B x N bool tensor for B = {cloud_descriptors.shape[0]} clouds and "
                         f"N = {bank.shape[0]} bank rows, got {negatives.dtype} {tuple(negatives.shape)}")
    own = -(cloud_descriptors - image_descriptors.detach()).pow(2).sum(1, keepdim=True)
    others = -(cloud_descriptors.pow(2).sum(1, keepdim=True) - 2 * cloud_descriptors @ bank.T + bank.pow(2).sum(1))
    logits = torch.cat([own, others.masked_fill(~negatives, float("-inf"))], 1) / temperature
    return F.cross_entropy(logits, torch.zeros(len(logits), dtype=torch.long, device=logits.device))


def clip_loss(image_embeddings: torch.Tensor, cloud_embeddings: torch.Tensor, temperature: float = 1.0) -> torch.Tensor:
    """LIP-Loc's loss (the CLIP symmetric cross-entropy with soft targets): row i of the batch is one image and the
    scan of the same timestamp, its only positive. logits = cloud @ image^T / T; the targets are the softmax of
    the mean same-modality similarity ((image @ image^T + cloud @ cloud^T) / 2 * T), which is near the identity
    for distinct places and shares the weight between near-duplicates; cross-entropy both ways, averaged."""
    if image_embeddings.dim() != 2 or image_embeddings.shape != cloud_embeddings.shape:
        raise ValueError(f"embeddings must be two B x D tensors of one shape, got {tuple(image_embeddings.shape)} and "
                         f"{tuple(cloud_embeddings.shape)}")
    if temperature <= 0:
        raise ValueError(f"temperature must be positive, got {temperature}")
    logits = cloud_embeddings @ image_embeddings.T / temperature
    similarity = (image_embeddings @ image_embeddings.T + cloud_embeddings @ cloud_embeddings.T) / 2
    targets = F.softmax(similarity * temperature, dim=-1)
    cloud_to_image = -(targets * F.log_softmax(logits, dim=-1)).sum(1)
    image_to_cloud = -(targets.T * F.log_softmax(logits.T, dim=-1)).sum(1)
    return ((cloud_to_image + image_to_cloud) / 2).mean()
