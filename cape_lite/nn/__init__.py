"""The networks: CAPE's Mesh-VAE-GAN, its losses and the rows it is compared with (chapter 04).

- :mod:`.model` — condition networks, graph-conv encoder and decoder, patchwise discriminator.
- :mod:`.losses` — the paper's Eq. 5–9.
- :mod:`.baselines` — PCA, CoMA-1, CoMA-4 and the ablations of Table 2.
- :mod:`.latent` — ex-post density estimation of the latent space.
"""
