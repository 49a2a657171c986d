"""Using a trained generator: dressing bodies, Fig. 5 and 6, the latent explorer (chapter 06).

- :mod:`.generate` — load the shipped model, dress a body, encode, interpolate, retarget.
- :mod:`.pose_response` — does the clothing follow the pose? The model's ΔD against the drape's.
- :mod:`.explore` — the interactive explorer; :mod:`.explore_widgets` its JupyterLab controls,
  :mod:`.explore_app` its trame web page.
"""
