"""CAPE-lite: the library behind the course that rebuilds "Learning to Dress 3D People in
Generative Clothing" (Ma et al., CVPR 2020).

The whole pipeline so far, in a few lines (``notebooks/00_welcome.ipynb``)::

    import torch, cape_lite
    body = cape_lite.load_body("openbody-7k")          # the open SMPL-format body
    out = body(betas=torch.zeros(1, 10), pose=torch.zeros(1, 72))
    out.vertices.shape                                  # (1, N, 3), metres, y up

and, once trained (``notebooks/05_training_and_evaluation.ipynb``), dressed::

    body = cape_lite.load_body("openbody-2k")
    d = cape_lite.dress(body, torch.zeros(10), torch.zeros(72), "shortlong", n=4)
"""
import os as _os

if _os.environ.get("CAPE_LITE_THREADS"):
    # a process started by a test worker (a notebook kernel under nbval) keeps its worker's threads
    from .config import apply_thread_policy as _apply_thread_policy
    _apply_thread_policy("worker")

from .body.smpl import (
    BodyModel, BodyOutput, load_body, shipped_bodies, JOINT_NAMES, PARENTS, PART_NAMES, CLOTHING_JOINTS)
from .config import get_profile
from .sample.generate import dress, load_pretrained

__version__ = "0.1.0"

__all__ = ["BodyModel", "BodyOutput", "load_body", "shipped_bodies", "get_profile", "load_pretrained", "dress",
           "JOINT_NAMES", "PARENTS", "PART_NAMES", "CLOTHING_JOINTS", "__version__"]
