"""The served route's geometry: numpy only, never torch.

Gravity and levelling (``gravity``), the (r, dz) descriptors (``descriptors``), the surface
layer for refinement (``surface``) and voxel grouping (``voxelize``). The paper network's
token geometry lives in ``soar.paper.geometry``.
"""
