"""``hil-sweep``: Monte-Carlo and parameter sweeps of lockstep flights.

``spec`` expands a sweep file into runs, ``runner`` flies one, ``engines`` spread them
over worker processes (``local``) or a Dask cluster (``dask``), ``results`` keeps the
rows on disk as each run ends, ``summary`` aggregates them per cell.
"""
