"""Studies: many emulated sessions as one study on Dask (dask.distributed), with mean and SD per grid point.

``spec`` reads and checks a study file and expands it into tasks, ``task`` runs
one task on a worker, ``runner`` schedules them (locally or on a cluster by
address) with resume, ``aggregate`` writes the results and ``report`` the
tables, plots and HTML. docs/studies.md is the user's guide.
"""
