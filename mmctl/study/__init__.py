"""Studies of many runs: sweep specifications, executors (local pool, Dask), resume, tables,
statistics, ensembles, comparisons and peers."""
