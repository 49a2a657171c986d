"""Clothing as displacements on the body: garments, the drape, datasets (chapter 02).

- :mod:`.clothing` — CAPE's four clothing types: names, indices, one-hot labels.
- :mod:`.garments` — outfits that share the body's topology: masks, looseness, fold factors.
- :mod:`.drape` — the physics-lite drape (position-based dynamics) that makes SynthCAPE.
- :mod:`.synthcape` — SynthCAPE: generation, the shipped sample, the cache.
- :mod:`.datasets` — the packed format shared by SynthCAPE and real CAPE; torch datasets.
- :mod:`.splits` — splits by whole sequence.
- :mod:`.cape_raw` — reading the real CAPE data when a user has it.
- :mod:`.detail` — measures that see detail (spectral bands, normals, spikes), one function each.
"""
