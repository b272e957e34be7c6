"""Running graphs: the run facade (:mod:`~dagpipe.execution.runner`: ``run``, ``plan``), the scheduler
that walks a graph's frames, the executors it hands tasks to (in process, a process pool, Dask), and
the live mode that follows a folder. Imports the model and the cache, nothing above.
"""
