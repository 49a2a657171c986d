"""Using a trained generator: dressing bodies, Fig. 5 and 6, the latent explorer (chapter 06).

- :mod:`.generate` — load the shipped model, dress a body, encode, interpolate, retarget.
- :mod:`.pose_response` — does the clothing follow the pose? The model's ΔD against the drape's.
- :mod:`.measures` — what Fig. 1, 5 and 6 claim of a generator: type control, locality, type switch,
  diversity against fresh garments draped cold, and the sampler they choose.
- :mod:`.explore_state` — what the explorer's controls set, as one checked value.
- :mod:`.explore` — the explorer: a state decoded and skinned into frames for its listeners.
- :mod:`.explore_view` — the frames drawn: vtk.js views in the browser, pyvista snapshots.
- :mod:`.explore_widgets`, :mod:`.explore_app` — its JupyterLab controls and its web page.
"""
