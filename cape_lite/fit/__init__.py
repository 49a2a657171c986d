"""Fitting bodies to images (chapter 08).

- :mod:`.render` — pinhole camera, hard rasteriser, differentiable soft silhouette.
- :mod:`.keypoints` — keypoints (OpenPose BODY_25 → SMPL's joints) and silhouettes, validated.
- :mod:`.priors` — the Gaussian-mixture pose prior, the angle and shape priors, Geman–McClure.
- :mod:`.smplify` — SMPLify on keypoints and SMPLify + CAPE on silhouettes.
- :mod:`.table3` — the paper's Table 3 on SynthCAPE.
"""
