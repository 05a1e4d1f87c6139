"""The networks: image network (ViT, MobileNetV2, GeM), voxel branch (voxeliser, VFE, sparse convolutions,
projection, cloud network), and the loaders that rebuild a trained network from its checkpoint."""
