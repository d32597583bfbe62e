"""The paper's class-incremental experiments on the simulated world (issue 13, docs/experiments.md).

`splits` says which simulated sequences each step holds and writes them, `sizes` how big a run is,
`results` is the one JSON file per finished (method, step), `runner` runs every method row through the
steps, and `report` turns a results folder into the paper's tables and the accuracy-matrix pictures.
`bench/cil.py` is the command.
"""
