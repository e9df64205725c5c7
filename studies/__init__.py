"""Study scripts that reproduce the paper's tables and compare methods (CSV/markdown + PNG).

Run one as ``python studies/NAME.py`` or ``needle-opt study NAME``; each accepts ``--trials``,
``--workers``, ``--out`` and (where it runs many trials) ``--scheduler`` for a Dask cluster.
"""
