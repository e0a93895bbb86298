"""Batch stimulus jobs on Dask (see issue: farm)."""
