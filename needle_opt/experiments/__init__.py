"""Many trials: the seeded, resumable, parallel runner (``runner``), its JSON-lines results file
(``results_file``) and a plan's predicted odds of success (``odds``)."""
