"""One class per obstacle kind, each registered by its ``kind`` (its TOML ``type``).

``primitives``: the :class:`Shape` interface and the analytic kinds (box, sphere, cylinder,
truncated cone); ``mesh``: closed triangle meshes (STL/OBJ/PLY); ``labelmap``: structures of a
labelled image (NIfTI); ``segmentation``: named segments of a 3D Slicer segmentation (``.seg.nrrd``,
a label map chosen by segment name); ``grid``: the signed-distance grid engine and its on-disk cache that
the image kinds share. Importing this package imports every module of this folder, which registers
every kind, including one dropped here (the image kinds load trimesh and nibabel / pynrrd lazily, on first use).
"""

import importlib as _importlib
import pkgutil as _pkgutil

from needle_opt.world.shapes.primitives import SHAPES, Box, Cylinder, Shape, Sphere, TruncatedCone, check_name, shape_from_dict

for _info in _pkgutil.iter_modules(__path__):
    if not _info.name.startswith("_"):
        _importlib.import_module(f"{__name__}.{_info.name}")

__all__ = ["SHAPES", "Shape", "Box", "Sphere", "Cylinder", "TruncatedCone", "check_name", "shape_from_dict"]
