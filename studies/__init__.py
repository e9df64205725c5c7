"""Study scripts that reproduce the paper's tables and compare methods (CSV/markdown + PNG + a results page).

Run one as ``needle-opt study NAME`` (``needle-opt study NAME --help`` lists its options) and all of
them, at their default sizes, as ``needle-opt study all``; each writes ``docs/results/<study>.md``
with its provenance (``studies._common.write_results_page``).
"""
