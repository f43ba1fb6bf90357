"""``oluc batch``: localize and score an archive of run directories on Dask.

``plan`` finds the runs and decides, from content hashes, which (run, method) tasks are already done; ``task`` is
what a worker runs for one of them (the same functions as ``oluc localize`` + ``oluc score``); ``engine`` puts the
tasks on a Dask cluster; ``summary`` writes ``summary.csv``, ``summary.json`` and ``report.html``.
"""
