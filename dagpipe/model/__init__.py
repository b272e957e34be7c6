"""The graph model: typed data, stages and their configs, units, the registry, graph files and the
graphs built from them, dataset frames, content digests, code fingerprints and cache keys.

The bottom layer: it imports only :mod:`dagpipe.errors` and :mod:`dagpipe.fileio`.
"""
