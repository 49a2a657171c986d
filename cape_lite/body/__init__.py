"""The body: the SMPL model function, its files, poses and the open body (chapter 01).

- :mod:`.smpl` — T(β, θ) = T̄ + B_S(β) + B_P(θ) posed by linear blend skinning; ``load_body``.
- :mod:`.lbs` — the skinning math: pose features, the kinematic chain, blended transforms, skin/unskin.
- :mod:`.smpl_files` — reading SMPL ``.npz``/``.pkl`` files without unpickling code.
- :mod:`.poses` — named poses, the motion library, joint limits, CAPE's pose condition.
- :mod:`.openbody`, :mod:`.openbody_build` — the open SMPL-format body built from ``anny``.
"""
