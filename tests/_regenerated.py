"""A packed dataset as another machine would regenerate it: the same frames of the same
generator, with the simulated floats off in their last bits and another quality report."""
import numpy as np

from cape_lite.data import datasets as ds


def regenerated_copy(data, path, body, betas_shift: float = 0.0, version=None):
    """Write ``data`` again at ``path`` with disp and pose nudged by float32 rounding, a different
    report and (optionally) other body shapes or generator version; returns the loaded copy."""
    gen = dict(data.meta["generator"])
    gen["quality"] = {**gen.get("quality", {}), "built_on": "another machine"}
    if version is not None:
        gen["version"] = version
    ulp = np.spacing(np.abs(data.disp).astype(np.float32))
    ds.pack(path, disp=data.disp + ulp, pose=data.pose + np.spacing(np.abs(data.pose).astype(np.float32)),
            betas=data.betas + betas_shift, outfit=data.outfit_names, seq_id=data.seq_id, motion=data.motion,
            frame=data.frame, body=body, garment_factors=data.factors, covered=data.covered, outfit_id=data.outfit_id,
            subject=data.subject, templates=data.templates, meta=gen)
    return ds.load(path, body)
