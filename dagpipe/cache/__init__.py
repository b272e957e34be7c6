"""The cache: entries stored by key, the run history and the memos a run keeps.

:class:`Cache` (what a run uses) and :func:`open_cache`, :func:`open_store`
(opening one by directory or URL) are here; the :class:`~dagpipe.cache.store.Store`
interface is alone in :mod:`dagpipe.cache.store`, with the stores beside it
(``memory``, ``local``, ``objects``, ``layered``), the run history in
``history`` and the conformance tests every store passes in ``testing``.
Imports the graph model below it (keys, digests, code fingerprints), nothing above.
"""

from dagpipe.cache.cache import Cache, open_cache, open_store

__all__ = ["Cache", "open_cache", "open_store"]
