"""illumgrid from Python: bake a volume's global illumination, shade it, save it, view it.

>>> import illumgrid
>>> baked = illumgrid.bake(values_zyx, spacing=(0.5, 0.5, 1.0))   # a numpy array (z, y, x)
>>> baked.show()                                                  # the viewer, in a notebook
>>> baked.shade(90.0).radiance                                    # what it shows there, per vertex
>>> baked.save("head.exr"); again = illumgrid.open("head.exr", values_zyx)

The bake itself is `illumgrid.worker`, the service and the command line `illumgrid.service`, the
page `illumgrid/web`; this package only ties them together for a Python session (docs/notebook.md).
"""
from illumgrid.illuminated import BakeMismatchError, IlluminatedVolume, as_volume, bake, open_bake as open

__all__ = ["BakeMismatchError", "IlluminatedVolume", "as_volume", "bake", "open"]
