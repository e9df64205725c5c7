"""One class per obstacle kind, each registered by its ``kind`` (its TOML ``type``).

``primitives``: the :class:`Shape` interface and the analytic kinds (box, sphere, cylinder,
truncated cone); ``mesh``: closed triangle meshes (STL/OBJ/PLY); ``labelmap``: structures of a
labelled image (NIfTI); ``segmentation``: named segments of a 3D Slicer segmentation (``.seg.nrrd``,
a label map chosen by segment name); ``grid``: the signed-distance grid engine and its on-disk cache that the
image kinds share. Importing this package registers every kind (the image kinds load trimesh and
nibabel / pynrrd lazily, on first use).
"""

from needle_opt.world.shapes.primitives import SHAPES, Box, Cylinder, Shape, Sphere, TruncatedCone, check_name, shape_from_dict
from needle_opt.world.shapes import labelmap as _labelmap, mesh as _mesh, segmentation as _segmentation  # noqa: F401,E402  (register the image-based kinds)

__all__ = ["SHAPES", "Shape", "Box", "Sphere", "Cylinder", "TruncatedCone", "check_name", "shape_from_dict"]
