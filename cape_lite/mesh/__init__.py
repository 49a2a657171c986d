"""Meshes as graphs — the stage every later one stands on (chapter 03, and chapter 01's geometry).

- :mod:`.topology` — a triangle mesh's connectivity, computed once (edges, adjacency, k-rings).
- :mod:`.geometry` — Rodrigues' formula, vertex normals, mesh edges, closest points.
- :mod:`.graph` — the normalised Laplacian, Chebyshev convolution, pooling layers.
- :mod:`.mesh_sampling` — CoMA's down/up-sampling matrices, cached by mesh.
- :mod:`.remesh` — repair and region-aware decimation of the open body's levels of detail.
"""
