"""Ready-made scenes and their data files.

``dbs.toml`` (with the reference paths ``dbs_path_A.csv`` / ``dbs_path_B.csv``) is the primitive
DBS scene behind :func:`needle_opt.world.scene.dbs_scene`; :func:`mni_dbs_scene` builds a DBS scene from
the ICBM152 2009a MNI template that nilearn ships (needs the ``anatomy`` extra; see :mod:`.mni`).
"""

from __future__ import annotations

from typing import Any

__all__ = ["mni_dbs_scene", "mni_segmentation", "require_anatomy"]


def mni_dbs_scene(side: str = "left", **kwargs: Any):
    """The MNI-template DBS scene (see :func:`needle_opt.world.scenes.mni.mni_dbs_scene`)."""
    from needle_opt.world.scenes.mni import mni_dbs_scene as build

    return build(side, **kwargs)


def mni_segmentation(**kwargs: Any):
    """The MNI-template segmentation (see :func:`needle_opt.world.scenes.mni.mni_segmentation`)."""
    from needle_opt.world.scenes.mni import mni_segmentation as build

    return build(**kwargs)


def require_anatomy(need: str = "the MNI scene") -> None:
    """Raise a ScenarioError with the install command unless the ``anatomy`` extra (nibabel,
    nilearn, trimesh) is installed; ``need`` says what needs it."""
    from needle_opt._files import optional_import

    for module in ("nibabel", "nilearn", "trimesh"):
        optional_import(module, need)
