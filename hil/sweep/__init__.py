"""Sweeps of many closed-loop runs (``hil sweep``): a base scenario, axes over any of its keys, a table of results.

:mod:`hil.sweep.spec` reads and validates sweep files, :mod:`hil.sweep.execute`
runs chunks of runs (in-process, local processes, a Dask cluster),
:mod:`hil.sweep.store` keeps finished chunks on disk so a sweep resumes,
:mod:`hil.sweep.run` ties them together and :mod:`hil.sweep.figures` draws the
robustness maps.
"""
