"""The served route's geometry: numpy only, never torch.

Gravity and levelling (``gravity``), the (r, dz) descriptors (``descriptors``) and the surface
layer for refinement (``surface``); every voxel grouping is ``soar_client.voxels``. The paper
network's token geometry lives in ``soar_paper.geometry``.
"""
