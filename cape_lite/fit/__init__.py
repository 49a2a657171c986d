"""Fitting bodies to images (chapter 08).

- :mod:`.render` — pinhole camera, hard rasteriser, differentiable soft silhouette.
- :mod:`.smplify` — SMPLify on keypoints and SMPLify + CAPE on silhouettes.
- :mod:`.table3` — the paper's Table 3 on SynthCAPE.
"""
