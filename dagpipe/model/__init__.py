"""The graph model: typed data, stages and their configs, units, the registry, graph files and the
graphs built from them, dataset frames, content digests, code fingerprints and cache keys.

The bottom layer: it imports only the base modules at the package's top (:mod:`dagpipe.errors`,
:mod:`dagpipe.fileio`, :mod:`dagpipe._plotting`).
"""
